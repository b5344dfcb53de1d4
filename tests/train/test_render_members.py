"""`python -m train.render` of a population's member: it finds the member's batch checkpoint under the population's
.batches/ and renders what the member's own single run renders."""

import importlib.util

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                reason="the optional extra mujoco is not installed")

RUN = ["--experiment", "swimmer", "--steps", "60", "--no-progress", "--set", "variants=random",
       "--set", "random_gain=3", "--set", "clip_steps=0"]


def test_a_population_member_renders_as_its_single_run(tmp_path, capsys):
    import imageio.v3 as iio

    from train.__main__ import main
    from train.render import main as render

    assert main([*RUN, "--seeds", "1:2", "--logdir", str(tmp_path / "pop")]) == 0
    assert main([*RUN, "--seed", "2", "--logdir", str(tmp_path / "single")]) == 0
    (pop,) = (tmp_path / "pop").iterdir()
    (single,) = (tmp_path / "single").iterdir()
    args = ["--steps", "24", "--every", "4", "--size", "96x72"]
    assert render([str(pop / "seed=2"), *args, "--out", str(tmp_path / "member.gif")]) == 0
    assert render([str(single), *args, "--out", str(tmp_path / "single.gif")]) == 0
    member, alone = iio.imread(tmp_path / "member.gif", index=None), iio.imread(tmp_path / "single.gif", index=None)
    assert member.shape == alone.shape == (6, 72, 96, 3)
    assert np.abs(member.astype(float) - alone.astype(float)).mean() < 1.0
    assert render([str(pop / "seed=1"), *args, "--out", str(tmp_path / "other.gif")]) == 0   # another member
    other = iio.imread(tmp_path / "other.gif", index=None)
    assert np.abs(other.astype(float) - alone.astype(float)).mean() > 1.0
    capsys.readouterr()
    assert render([str(tmp_path / "pop" / pop.name / "seed=2"), *args, "--variant", "tipi"]) == 2
    assert "variant 'tipi' was not run" in capsys.readouterr().err
