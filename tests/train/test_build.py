"""``train.runner.build_setup`` builds with the experiment's builder and then moves the modules with ``.to()``;
the loop stacks the member and builds its batched rule, once, from the member's rule record, whose parameters
must still be the member controller's (``nn.Module.to`` keeps each Parameter object and swaps its data): the
loop's optimizer then steps the stacked float32 parameters of the controller it runs."""

import importlib.util

import pytest
import torch

from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import Loop
from pitorch.train.runner import build_setup
from pitorch.train.tensorboard import RunLogger

# the MyoSuite bodies share one config class and one code path: the hand (the cheapest to make) stands for them
NAMES = sorted(name for name, exp in EXPERIMENTS.items() if exp.run is None and name not in ("myoarm", "myoleg"))


def _optimizer(rule):
    opt = getattr(rule, "optimizer", None)
    return opt if isinstance(opt, torch.optim.Optimizer) else None


def _record_params(record) -> list | None:
    """The member parameters a rule record names (None for a record that learns nothing)."""
    if hasattr(record, "groups"):
        return [p for g in record.groups for p in g["params"]]
    return getattr(record, "params", None)


@pytest.mark.parametrize("name", NAMES)
def test_optimizers_follow_the_parameters_moved_to_float32(name, tmp_path):
    if name in ("swimmer", "halfcheetah", "overactuated") and importlib.util.find_spec("mujoco") is None:
        pytest.skip("the optional extra mujoco is not installed")
    if name.startswith("myo") and importlib.util.find_spec("myosuite") is None:
        pytest.skip("the optional extra myo is not installed")
    exp = EXPERIMENTS[name]
    cfg = apply_overrides(exp.config(), {"steps": 30, "warmup": 5, "log_every": 10, "checkpoint_every": 20,
                                         "dtype": "float32"} | ({"clip_steps": 0} if hasattr(exp.config(), "clip_steps")
                                                                else {}))
    checked = 0
    for k, (variant, options) in enumerate(exp.variants(cfg)):
        setup = build_setup(exp, cfg, options, "cpu", torch.float32)
        member_params = _record_params(setup.rule)
        if member_params is None:
            continue
        assert not hasattr(setup.rule, "optimizer"), "a record builds no optimizer"
        own = {id(p) for p in setup.controller.parameters()}
        assert all(id(p) in own for p in member_params), variant
        run_dir = tmp_path / f"v{k}"
        loop = Loop(setup, run_dir, cfg, progress=False)
        opt = _optimizer(loop.setup.rule)
        params = {id(p) for p in loop.setup.controller.parameters()}
        for group in opt.param_groups:
            for p in group["params"]:
                assert p.dtype == torch.float32, (variant, p.dtype)
        before = [p.detach().clone() for g in opt.param_groups for p in g["params"]]
        logger = RunLogger(run_dir)
        loop.run(cfg.steps, logger)
        logger.close()
        after = [p.detach() for g in opt.param_groups for p in g["params"]]
        assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True)), \
            f"{variant}: the optimizer did not change the parameters it holds"
        assert all(a.dtype == torch.float32 for a in after)
        held = {id(p) for g in opt.param_groups for p in g["params"]}
        assert held & params, f"{variant}: the optimizer holds none of the controller's parameters"
        if hasattr(loop.setup.world, "close"):
            loop.setup.world.close()
        checked += 1
    if name != "landscape":
        assert checked, "no variant of this experiment has an optimizer: the test checks nothing"
