"""Device plumbing, tested on the CPU: every experiment runs with torch's default device set to ``meta``.

The modules live on the CPU; a tensor that some code path creates without naming a device (``torch.eye(n)``,
``torch.as_tensor(array)``) lands on ``meta`` and the first operation that mixes it with the CPU tensors
raises, as it would with a CUDA run and a CPU-made tensor. Nothing here needs a GPU."""

import importlib.util

import pytest
import torch

from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import Loop
from pitorch.train.members import make_members
from pitorch.train.stacking import stack_setups
from pitorch.train.tensorboard import RunLogger, RunLoggers

# landscape has no modules and no configured device: its closed-form grid lives on the default device; the
# MyoSuite bodies share one config class and one code path, and the hand (the cheapest to make) stands for them
NAMES = sorted(name for name, exp in EXPERIMENTS.items() if exp.run is None and name not in ("myoarm", "myoleg"))


@pytest.mark.parametrize("P", [1, 2])
@pytest.mark.parametrize("name", NAMES)
def test_no_tensor_is_made_on_the_default_device(name, P, tmp_path):
    """A single run (P = 1) and a population of two (stacking, the batched rules, the per-member guard and
    diagnostics, the members' noise) make every tensor on their own device."""
    if name in ("swimmer", "halfcheetah", "overactuated") and importlib.util.find_spec("mujoco") is None:
        pytest.skip("the optional extra mujoco is not installed")
    if name.startswith("myo") and importlib.util.find_spec("myosuite") is None:
        pytest.skip("the optional extra myo is not installed")
    exp = EXPERIMENTS[name]
    overrides = {"steps": 25, "warmup": 5, "log_every": 10, "checkpoint_every": 20, "batch": 4 if P == 1 else 16}
    if name in ("swimmer", "halfcheetah", "overactuated") or name.startswith("myo"):
        overrides |= {"batch": 1, "clip_steps": 0}
    cfg = apply_overrides(exp.config(), overrides)
    members = make_members(cfg, seeds=list(range(1, P + 1)))
    for k, (variant, options) in enumerate(exp.variants(cfg)):
        setups = [exp.build(m.cfg, options, torch.Generator().manual_seed(m.cfg.seed)) for m in members]
        stacked = stack_setups(setups)
        run_dir = tmp_path / f"v{k}"
        loop = Loop(stacked, run_dir, cfg, [m.cfg for m in members], progress=False)
        loggers = RunLoggers(RunLogger(run_dir / m.name) for m in members)
        with torch.device("meta"):
            assert loop.run(25, loggers) == "done", variant
        loggers.close()
        if hasattr(stacked.world, "close"):
            stacked.world.close()
