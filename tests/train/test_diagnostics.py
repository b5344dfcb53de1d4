"""train.diagnostics.diagnostics: the logged PI of the model's and the world's loops, per member, against the
closed form of each member's loop alone; the two loops of n ≤ 2 taken as one batch give the numbers of two."""

import math

import torch

import pitorch
from pitorch.train import diagnostics as diag
from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.runner import build_setup
from pitorch.train.stacking import stack_setups


def _sweep_members(gains):
    """Stacked sweep members (the variant that learns c) with initial controller gains ``gains``."""
    exp = EXPERIMENTS["sweep"]
    setups = []
    for k, c in enumerate(gains):
        cfg = apply_overrides(exp.config(), {"batch": "8", "seed": str(k + 1), "c": str(c)})
        setups.append(build_setup(exp, cfg, exp.variants(cfg)[1][1], torch.device("cpu"), torch.float64))
    return stack_setups(setups)


def _alone(R, D):
    try:
        return float(pitorch.predictive_information(R, D))
    except (pitorch.UnstableDynamicsError, ValueError):
        return math.nan


def test_each_members_pi_is_its_own_loops_and_one_batch_equals_two(monkeypatch):
    su = _sweep_members([0.6, 0.3])
    with torch.no_grad():
        su.controller.c[1] = 1.5   # |c| > 1: member 1's world loop R = c U(φ) has no stationary state (NaN)
    world, controller, model = su.world, su.controller, su.model
    out = diag.diagnostics(world, controller, model)
    C = controller.C.detach()
    R_model, R_true = model.closed_loop(C), world.closed_loop(C)
    D_true = world.noise_covariance(controller.D2).expand_as(R_true)
    for k in range(2):
        for tag, R, D in (("info/pi_model", R_model, model.D), ("info/pi_true", R_true, D_true)):
            want = _alone(R[k], D[k])
            got = float(out[tag][k])
            assert (math.isnan(want) and math.isnan(got)) or got == want, (tag, k, got, want)
    assert math.isnan(float(out["info/pi_true"][1])) and not math.isnan(float(out["info/pi_true"][0]))
    radius = torch.linalg.eigvals(R_true).abs().amax(-1)
    assert torch.equal(out["controller/spectral_radius"], radius)
    assert diag._together(R_model, model.D, R_true, D_true)
    monkeypatch.setattr(diag, "_together", lambda *a: False)   # the loops one at a time
    apart = diag.diagnostics(world, controller, model)
    assert apart.keys() == out.keys()
    for tag in out:
        assert torch.equal(out[tag].nan_to_num(), apart[tag].nan_to_num()), tag
        assert torch.equal(out[tag].isnan(), apart[tag].isnan()), tag
