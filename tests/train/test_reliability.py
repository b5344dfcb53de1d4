"""Reliability: extreme and random inputs give a finite correct result or a documented error (never a silent
NaN); divergence is guarded; a diverging world stops with a clear error after a checkpoint; missing extras
are named; SIGTERM stops cleanly."""

import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import random_spd, random_stable, run_train
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import pitorch
from pitorch.optim import HebbianPI, PullbackGradient

ROOT = Path(__file__).resolve().parents[2]
DOCUMENTED = (pitorch.UnstableDynamicsError, ValueError)


@st.composite
def loops(draw):
    """Random and extreme linear loops: n = 1 … 5, spectral radius up to 0.9999 (and beyond 1), D from well
    conditioned to nearly singular, float32 and float64, optional batch dimension."""
    n = draw(st.integers(1, 5))
    rho = draw(st.sampled_from([0.0, 0.1, 0.5, 0.9, 0.99, 0.999, 0.9999, 1.0, 1.0001, 2.0]))
    cond = draw(st.sampled_from([1.0, 10.0, 1e4, 1e8, 1e12]))
    seed = draw(st.integers(0, 2**16))
    normal = draw(st.booleans())
    dtype = draw(st.sampled_from([torch.float64, torch.float32]))
    batch = draw(st.sampled_from([(), (1,), (3,)]))
    R = random_stable(n, max(rho, 1e-12), seed, normal=normal) if rho > 0 else np.zeros((n, n))
    D = random_spd(n, seed + 1, cond=cond)
    R = torch.tensor(R, dtype=dtype).expand(*batch, n, n)
    D = torch.tensor(D, dtype=dtype)
    return R, D, draw(st.integers(1, 4))


def _finite(x):
    return bool(torch.isfinite(x).all())


def _well_posed(R, D) -> bool:
    """Inputs on which every function must succeed: stable with margin and a well-conditioned D, for the
    precision at hand. An error there is a bug, not a documented refusal."""
    rho = pitorch.spectral_radius(R).max().item()
    lam = torch.linalg.eigvalsh(D.double())      # of D as stored: rounding can make it singular or indefinite
    cond = (lam.max() / lam.min()).item() if lam.min() > 0 else math.inf
    if R.dtype == torch.float64:
        return rho <= 0.99 and cond <= 1e8
    return rho <= 0.9 and cond <= 1e4


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(loops())
def test_pi_is_finite_or_a_documented_error(case):
    R, D, tau = case
    try:
        pi = pitorch.predictive_information(R, D, tau=tau)
    except DOCUMENTED:
        assert not _well_posed(R, D), "a stable, well-conditioned loop was refused"
        return
    assert _finite(pi) and bool((pi >= 0).all()), pi     # a mutual information, >= 0 in floating point too
    # against the other solver where the problem is well conditioned (with cond D = 1e12 the PI is ~27 nats and the
    # two solvers agree to ~4e-6 relative only: Hypothesis found such a case)
    if R.dtype == torch.float64 and _well_posed(R, D):
        ref = pitorch.predictive_information(R, D, tau=tau, method="kronecker") if R.shape[-1] <= 8 else pi
        torch.testing.assert_close(pi, ref, rtol=1e-6, atol=1e-8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(loops())
def test_lyapunov_solution_has_a_small_residual_or_raises(case):
    R, D, _ = case
    try:
        S = pitorch.lyapunov(R, D)
    except DOCUMENTED:
        assert not _well_posed(R, D), "a stable, well-conditioned loop was refused"
        assume(False)
        return
    assert _finite(S)
    residual = S - R @ S @ R.mT - D
    scale = S.abs().amax() + D.abs().amax()
    tol = 1e-9 if R.dtype == torch.float64 else 1e-3
    assert (residual.abs().amax() / scale).item() < tol


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(loops())
def test_gradients_are_finite_or_the_forward_raises(case):
    R, D, tau = case
    R = R.detach().clone().requires_grad_()
    try:
        K = pitorch.pi_objective(R, D, damping=0.01, tau=tau).sum()
    except DOCUMENTED:
        assert not _well_posed(R, D), "a stable, well-conditioned loop was refused"
        return
    K.backward()
    assert _finite(R.grad)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(loops())
def test_whitened_operator_finite_or_raises(case):
    R, D, tau = case
    try:
        W = pitorch.whitened_operator(R, D, tau=tau)
    except DOCUMENTED:
        assert not _well_posed(R, D), "a stable, well-conditioned loop was refused"
        return
    assert _finite(W)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.sampled_from([1.0, 1e-6, 1e-12, 0.0]), st.sampled_from([torch.float64, torch.float32]),
       st.integers(1, 3))
def test_pullback_with_near_singular_V(n, smallest, dtype, batch):
    """A near-singular V either gives a finite step or the documented SingularMetricError; never NaN."""
    V = torch.diag(torch.tensor([1.0] * (n - 1) + [smallest], dtype=dtype))
    C = torch.nn.Parameter(torch.zeros(n, n, dtype=dtype))
    C.grad = torch.ones(n, n, dtype=dtype)
    opt = PullbackGradient([C], lr=0.1, response=V)
    try:
        opt.step()
    except ValueError as exc:
        assert "singular" in str(exc)
        return
    assert _finite(C)
    s = torch.randn(batch, n, dtype=dtype)
    heb = HebbianPI([C], lr=0.1, response=V)
    try:
        heb.step(s)
    except ValueError as exc:  # an exactly singular V: "V is singular"
        assert "singular" in str(exc).lower()
        return
    assert _finite(C)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_inputs_are_named(bad):
    R = torch.tensor([[0.5, bad], [0.0, 0.5]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"R must be finite, found .* at index \(0, 1\)"):
        pitorch.predictive_information(R, torch.eye(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="s must be finite"):
        HebbianPI([torch.nn.Parameter(torch.zeros(2, 2))], response=torch.eye(2)).step(
            torch.tensor([[0.0, bad]]))


def test_estimators_reject_nonfinite_samples():
    x = torch.randn(100, 2, dtype=torch.float64)
    x[10, 1] = float("nan")
    for f in (pitorch.gaussian_pi, pitorch.ksg_pi):
        with pytest.raises(ValueError, match="finite"):
            f(x)


# ---- the loop ---------------------------------------------------------------------------------------------

def test_undamped_stationary_stays_finite_under_the_guard(tmp_path):
    """`stationary --set damping=0`: the PI grows towards the stability boundary; the guard keeps every
    logged value finite and reports itself under guard/..."""
    import json

    run_train("--experiment", "stationary", "--set", "damping=0", "--steps", "800", "--no-progress",
              "--logdir", str(tmp_path))
    run_dir = next(tmp_path.iterdir())
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for row in rows:
        for k, v in row.items():
            assert isinstance(v, (int, float)) and math.isfinite(v), (row["step"], k, v)
    last = rows[-1]
    assert last["controller/spectral_radius"] < 1
    assert last.get("guard/shrunk", 0) + last.get("guard/rejected", 0) > 0
    assert last["info/pi_true"] > 3.0   # beyond the damped fixed point (2.41): the PI climbs towards the boundary


class _NaNWorld(torch.nn.Module):
    """A LinearWorld that returns NaN from its 25th step on."""

    def __init__(self, inner, at):
        super().__init__()
        self.inner, self.at, self.t = inner, at, 0
        self.batch = inner.batch

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.inner, name)

    def reset(self):
        return self.inner.reset()

    def step(self, a):
        self.t += 1
        s = self.inner.step(a)
        return s * float("nan") if self.t >= self.at else s


def test_diverging_world_stops_with_step_and_values_after_a_checkpoint(tmp_path):
    from pitorch.train.checkpoint import load
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.loop import Loop, WorldDivergedError
    from pitorch.train.tensorboard import RunLogger

    exp = EXPERIMENTS["consistency"]
    cfg = apply_overrides(exp.config(), {"steps": 100, "batch": 4, "warmup": 5})
    setup = exp.build(cfg, {"rule": "pullback"}, torch.Generator().manual_seed(0))
    loop = Loop(setup, tmp_path, cfg, progress=False)
    loop.setup.world = _NaNWorld(loop.setup.world, at=25)   # the loop's world: the member's, stacked
    logger = RunLogger(tmp_path)
    with pytest.raises(WorldDivergedError, match=r"non-finite sensor value at step 25: s\[0\] = \[nan"):
        loop.run(100, logger)
    logger.close()
    state = load(tmp_path / "checkpoint.pt")
    assert state["step"] == 24 and bool(torch.isfinite(state["world"]["inner.state"]).all())


@pytest.mark.parametrize("variant", ["tipi", "sox"])
def test_a_non_finite_forward_model_is_named_by_the_loops_rule(variant, tmp_path):
    """The loop tests the sensors, not the forward model: TiPI's and Sox's own finiteness test of A, S, b is
    what names a model gone NaN, through the real tanh-chain run (without it Sox ends in a LAPACK error)."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.loop import Loop
    from pitorch.train.tensorboard import RunLogger

    exp = EXPERIMENTS["tanh-chain"]
    cfg = apply_overrides(exp.config(), {"steps": 4, "warmup": 0, "variants": variant, "log_every": 100,
                                         "checkpoint_every": 100})
    ((_, options),) = exp.variants(cfg)
    loop = Loop(exp.build(cfg, options, torch.Generator().manual_seed(1)), tmp_path, cfg, progress=False)
    model = loop.setup.model
    with torch.no_grad():   # A, and the statistics a least-squares model recomputes it from
        for name in ("A", "Rxy"):
            if hasattr(model, name):
                getattr(model, name)[..., 0, 0] = float("nan")
    logger = RunLogger(tmp_path)
    try:
        with pytest.raises(ValueError, match="model A must be finite, found NaN or inf"):
            loop.run(cfg.steps, logger)
    finally:
        logger.close()


def test_missing_extra_exits_2_naming_it(monkeypatch, capsys, tmp_path):
    from pitorch.train.__main__ import main

    monkeypatch.setitem(sys.modules, "mujoco", None)
    assert main(["--experiment", "swimmer", "--logdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "pip install 'pitorch[mujoco]'" in err
    assert not any(tmp_path.iterdir())


def test_sigterm_stops_cleanly_after_a_checkpoint(tmp_path):
    """SIGTERM at loop step 180 of a 100 000-step run (``PITORCH_FAULT``, not a timer): the run stops at the step
    boundary, checkpoints, exits 130 and says how to continue; it did not run to its end."""
    import json

    env = dict(os.environ, OMP_NUM_THREADS="1", PITORCH_FAULT="SIGTERM@180")
    done = subprocess.run([sys.executable, "-m", "train", "--experiment", "hebbian", "--steps", "100000",
                           "--no-progress", "--set", "log_every=10", "--logdir", str(tmp_path)], cwd=ROOT, env=env,
                          text=True, capture_output=True, timeout=120)
    assert done.returncode == 130 and "Traceback" not in done.stderr, done.stderr
    assert "continue with: python -m train --resume" in done.stdout
    run_dir = next(tmp_path.iterdir())
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "interrupted"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 180   # stopped right after the signal, far from the end
    from pitorch.train.checkpoint import load

    assert load(run_dir / "checkpoint.pt")["step"] == 180


# ---- findings of the review (each failed before its fix) ----------------------------------------------------

@pytest.mark.parametrize("scale", [1e-4, 1e-3, 1e-2, 0.1])
def test_small_pi_keeps_relative_precision_in_float32(scale):
    """PI ≈ ½ tr(R Rᵀ)/… for tiny R: float32 must not round 1 + tiny to 1 (relative error < 1e-4)."""
    R64 = scale * torch.tensor([[0.3, -0.5], [0.4, 0.2]], dtype=torch.float64)
    D64 = torch.diag(torch.tensor([0.5, 1.5], dtype=torch.float64))
    ref = pitorch.predictive_information(R64, D64).item()
    got = pitorch.predictive_information(R64.float(), D64.float()).item()
    assert got == pytest.approx(ref, rel=1e-4)
    ref_tl = pitorch.time_local_pi(R64, D64, 3).item()
    assert pitorch.time_local_pi(R64.float(), D64.float(), 3).item() == pytest.approx(ref_tl, rel=1e-4)


def test_float32_D_with_float64_R_is_judged_in_float32():
    g = torch.Generator().manual_seed(0)
    V = torch.randn(16, 16, generator=g)
    D = torch.eye(16) + V @ torch.diag(torch.rand(16, generator=g)) @ V.T      # float32, asymmetric by ~1e-7
    R = 0.5 * torch.eye(16, dtype=torch.float64)
    S = pitorch.lyapunov(R, D)
    assert S.dtype == torch.float64 and torch.equal(S, S.mT)


def test_whitened_operator_gradient_is_finite_at_isotropic_sigma():
    R = (0.5 * torch.eye(2, dtype=torch.float64)).requires_grad_()
    pitorch.whitened_operator(R, torch.eye(2, dtype=torch.float64)).sum().backward()
    assert bool(torch.isfinite(R.grad).all())
    X = torch.tensor([[0.4, 0.1], [-0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    D = torch.tensor([[1.0, 0.3], [0.3, 2.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda R: pitorch.whitened_operator(R, D, tau=2), (X,))


def test_overflow_of_a_stable_but_far_from_normal_R_is_not_called_unstable():
    R = torch.tensor([[0.5, 1e22], [0.0, 0.5]], dtype=torch.float32)
    with pytest.raises(ValueError, match="not representable") as info:
        pitorch.lyapunov(R, torch.eye(2))
    assert not isinstance(info.value, pitorch.UnstableDynamicsError)


def test_dtype_and_integer_edge_cases():
    with pytest.raises(ValueError, match="float32 or float64"):
        pitorch.lyapunov(0.5 * torch.eye(2, dtype=torch.float16), torch.eye(2, dtype=torch.float16))
    R, D = 0.5 * torch.eye(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)
    assert pitorch.predictive_information(R, D, tau=np.int64(2)).item() == pytest.approx(
        pitorch.predictive_information(R, D, tau=2).item())
    from pitorch.rules import gamma_from_damping
    with pytest.raises(ValueError, match="no fixed point"):
        gamma_from_damping(0.6, 1.0)
    with pytest.raises(ValueError, match="Invalid maximize"):
        HebbianPI([torch.nn.Parameter(torch.zeros(2, 2))], response=torch.eye(2), maximize="yes")


def test_hebbian_damping_on_one_trajectory_is_nearly_unbiased():
    """The damping term multiplies two half-batch averages: rows from one long trajectory give (nearly) the
    same mean step as independent samples (the product of two per-row pairs would be biased by P² + tr P·P)."""
    R = 0.7 * pitorch.rotation(torch.tensor(0.4, dtype=torch.float64))
    I2 = torch.eye(2, dtype=torch.float64)
    C = torch.nn.Parameter(R.clone())
    opt = HebbianPI([C], lr=1.0, response=I2, damping=0.5)
    g = torch.Generator().manual_seed(0)
    T = 200_000
    xi = torch.randn(T, 2, dtype=torch.float64, generator=g)
    traj = torch.zeros(T, 2, dtype=torch.float64)
    s = torch.zeros(2, dtype=torch.float64)
    for t in range(T):  # noqa: B007
        s = R @ s + xi[t]
        traj[t] = s
    Sigma = pitorch.lyapunov(R, I2)
    exact = (Sigma - 0.5 * Sigma @ Sigma) @ R
    d = opt.direction(C.detach(), traj, True, 0.5)
    assert torch.dist(d, exact).item() < 0.05 * exact.norm().item() + 0.05


@pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="the optional extra mujoco is not installed")
@pytest.mark.parametrize("env_id,match", [("NoSuchBody-v0", "cannot be made"), ("Reacher-v5", "has no joint range"),
                                          ("InvertedPendulum-v5", "not a hinge")])
def test_unusable_body_exits_2_before_a_run_directory(env_id, match, capsys, tmp_path):
    from pitorch.train.__main__ import main

    assert main(["--experiment", "halfcheetah", "--set", f"env_id={env_id}", "--logdir", str(tmp_path)]) == 2
    err = " ".join(capsys.readouterr().err.split())   # the message is wrapped at 110 columns
    assert f"env_id = '{env_id}'" in err and "cannot be used" in err and match in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_tiny_pi_is_non_negative_and_exactly_zero_without_dynamics(n, dtype):
    """R = 0: s_{t+1} is independent of s_t, so the PI is exactly 0 (for every τ). R = 1e-4 X: the PI is
    ½ ln|1 + D⁻¹ R Σ Rᵀ| = ½ tr(D⁻¹ R D Rᵀ) (1 + O(1e-8)), a first-order expansion computed here in float64;
    the library must be >= 0 and within 1e-4 relative of it in both precisions (a difference of log-determinants
    loses it, and can go negative, at this size)."""
    g = torch.Generator().manual_seed(n)
    X = torch.randn(n, n, generator=g, dtype=torch.float64)
    D = torch.eye(n, dtype=torch.float64) + 0.3 * (X @ X.mT) / n
    for tau in (1, 2):
        zero = pitorch.predictive_information(torch.zeros(n, n, dtype=dtype), D.to(dtype), tau=tau)
        assert zero.item() == 0.0
    R = 1e-4 * X
    expansion = 0.5 * torch.trace(torch.linalg.solve(D, R @ D @ R.mT)).item()
    got = pitorch.predictive_information(R.to(dtype), D.to(dtype))
    assert got.item() >= 0
    assert got.item() == pytest.approx(expansion, rel=1e-4)
