"""`python -m train.render` of a population's member: it finds the member's batch checkpoint under the population's
.batches/ and renders what the member's own single run renders."""

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                reason="the optional extra mujoco is not installed")

RUN = ["--experiment", "swimmer", "--steps", "60", "--no-progress", "--set", "variants=random",
       "--set", "random_gain=3", "--set", "clip_steps=0"]


def _run(module: str, *args) -> subprocess.CompletedProcess:
    # a process of its own: rendering needs a fresh OpenGL context (a test before may have tried a broken backend)
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)


@pytest.mark.slow
def test_a_population_member_renders_as_its_single_run(tmp_path):
    import imageio.v3 as iio

    from pitorch.train.__main__ import main

    assert main([*RUN, "--seeds", "1:2", "--logdir", str(tmp_path / "pop")]) == 0   # training needs no GL
    assert main([*RUN, "--seed", "2", "--logdir", str(tmp_path / "single")]) == 0
    (pop,) = (tmp_path / "pop").iterdir()
    (single,) = (tmp_path / "single").iterdir()
    args = ["--steps", "24", "--every", "4", "--size", "96x72"]
    frames = {}
    for name, path in (("member", pop / "seed=2"), ("single", single), ("other", pop / "seed=1")):
        out = _run("train.render", str(path), *args, "--out", str(tmp_path / f"{name}.gif"))
        assert out.returncode == 0, out.stderr[-2000:]
        frames[name] = iio.imread(tmp_path / f"{name}.gif", index=None).astype(float)
    assert frames["member"].shape == frames["single"].shape == (6, 72, 96, 3)
    assert np.abs(frames["member"] - frames["single"]).mean() < 1.0
    assert np.abs(frames["other"] - frames["single"]).mean() > 1.0   # another member renders another body
    bad = _run("train.render", str(pop / "seed=2"), *args, "--variant", "tipi")
    assert bad.returncode == 2 and "variant 'tipi' was not run" in bad.stderr
