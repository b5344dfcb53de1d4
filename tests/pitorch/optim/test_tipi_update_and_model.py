"""pitorch.optim.tipi_update and TiPI's constructor and forward model: the documented defaults, every
argument's check in full, the model given as an object, a callable or a tuple, against the rule written out."""

import re

import numpy as np
import pytest
import torch
from tipi_references import F32, F64, MODEL, make_opt, problem, ref_run, ref_update, took

import pitorch.small as small_paths
from pitorch.optim import TiPI
from pitorch.optim.tipi import tipi_update
from pitorch.optim.tipi_update import _check_buffer

# -- tipi_update ----------------------------------------------------------------------------------------------

def test_tipi_update_names_a_sensor_buffer_of_the_wrong_width():
    C, h, (A, S, _), _ = problem()
    s = torch.zeros(2, 1, 3, dtype=F64)
    a = z = torch.zeros(2, 1, 2, dtype=F64)
    with pytest.raises(ValueError) as info:
        tipi_update(C, h, A, S, s, a, z, torch.zeros(2, 1, 2, dtype=F64), torch.eye(2, dtype=F64))
    assert str(info.value) == "s must be a tensor of shape (2, 1, 2), got (2, 1, 3)"


def test_check_buffer_writes_a_free_dimension_as_a_question_mark():
    x = torch.zeros(5, 3)
    assert _check_buffer(x, "q", (None, 3)) is x
    with pytest.raises(ValueError) as info:
        _check_buffer(torch.zeros(5, 2), "q", (None, 3))
    assert str(info.value) == "q must be a tensor of shape ('?', 3), got (5, 2)"


def test_tipi_update_and_the_torch_path_make_no_tensor_on_the_default_device(monkeypatch):
    """Σ + λ 1, C_native, Σ₀, the step counter and a missing b follow C (CPU), not torch's default device
    (``meta`` here): the same numbers as under the usual default."""
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 0)
    C, h, (A, S, _), sensors = problem(B=2, T=4)
    s = torch.stack(sensors[:3])
    z = s @ C.T + h
    args = (C, h, A, S, s, torch.tanh(z), z, 0.05 * s, 0.01 * torch.eye(2, dtype=F64))
    want = ref_update(*(x.numpy() for x in args), damping=0.5)
    with torch.device("meta"):
        got = tipi_update(*args, damping=0.5)
        Cp, hp, opt = make_opt(C, h, (A, S), damping=0.5)       # (A, S): b = 0 is made by the optimizer
        for x in sensors:
            opt.step(x)
    for x, w in zip(got, want, strict=True):
        np.testing.assert_allclose(x.numpy(), w, rtol=1e-12, atol=1e-15)
    rC, rh, rSigma, _ = ref_run(C, h, (A, S, torch.zeros(2, dtype=F64)), sensors, damping=0.5)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(opt.state[Cp]["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)
    assert opt.state[Cp]["step"].device.type == "cpu" and int(opt.state[Cp]["step"]) == 4


# -- TiPI: the documented defaults and the constructor's checks --------------------------------------------------

def test_constructor_keeps_the_documented_defaults():
    """The defaults of the docstring (LpzRobots' pimax.cpp): ε_C 0.1, τ 2, α 1, d 1e-5, native 1.2, the metric,
    ε_Σ 0.01, f_h 1 and the clip radii 0.015 (ΔC), 0.05 (Δh), 0.05 (damping), 0.1 (δs_t)."""
    C, h, model, _ = problem()
    _, _, opt = make_opt(C, h, model)
    group = {k: v for k, v in opt.param_groups[0].items() if k != "params"}
    want = dict(lr=0.1, tau=2, sense=1.0, damping=1e-5, native=1.2, metric=True, cov_rate=0.01, bias_factor=1.0,
                clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1)
    assert {k: group[k] for k in want} == want


def _params(C=None, h=None):
    C = torch.eye(2, dtype=F64) if C is None else C
    h = torch.zeros(C.shape[:-1], dtype=C.dtype) if h is None else h
    return [C, h]


STACKED = tuple(torch.stack([x, x]) for x in MODEL)


@pytest.mark.parametrize(("params", "kwargs", "message"), [
    (_params(), dict(impl="fused"), "Invalid impl: 'fused' (expected one of 'auto', 'torch', 'numpy')"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone()), dict(impl="numpy", model=STACKED),
     "Invalid impl: 'numpy' runs one learner (C of shape (m, n) or (1, m, n)) on the CPU in float32 or float64; "
     "got C of shape (2, 2, 2), torch.float64 on cpu"),
    (_params(), dict(lr=torch.tensor([0.1, 0.2], dtype=F64)),
     "Invalid learning rate: one rate per member needs C of shape (P, m, n) with P = 2, got C of shape (2, 2)"),
    (_params(), dict(check_finite=1), "Invalid check_finite flag: 1"),
    (_params(), dict(bias_factor=-1.0), "Invalid bias_factor: -1.0 (expected a number >= 0.0)"),
    (_params(), dict(model=None), "Invalid model: TiPI needs model= (the forward model's A, S, b)"),
    (_params()[:1], {}, "Invalid params: TiPI needs params=[C, h] (one group, C of shape (m, n) then h of shape "
                        "(m,)), got parameter shapes [[(2, 2)]]"),
    (_params(torch.zeros(0, 2, dtype=F64)), {}, "Invalid params: the first parameter must be the controller matrix "
                                                "C of shape (m, n), or (P, m, n) for P members, got shape (0, 2) "
                                                "and dtype torch.float64"),
    (_params(torch.zeros(2, 0, dtype=F64)), {}, "Invalid params: the first parameter must be the controller matrix "
                                                "C of shape (m, n), or (P, m, n) for P members, got shape (2, 0) "
                                                "and dtype torch.float64"),
    (_params(torch.eye(2, dtype=torch.int64)), {}, "Invalid params: the first parameter must be the controller "
                                                   "matrix C of shape (m, n), or (P, m, n) for P members, got shape "
                                                   "(2, 2) and dtype torch.int64"),
    (_params(h=torch.zeros(2, dtype=F32)), {}, "Invalid params: the second parameter must be the bias h of shape "
                                               "(2,) with C's dtype torch.float64, got shape (2,) and dtype "
                                               "torch.float32"),
    (_params(torch.zeros(2, 2, 2, 2, dtype=F64)), dict(model=STACKED),
     "Invalid params: the first parameter must be the controller matrix C of shape (m, n), or (P, m, n) for P "
     "members, got shape (2, 2, 2, 2) and dtype torch.float64"),
    (_params(torch.zeros(2, 2, 0, dtype=F64)), dict(model=STACKED),
     "Invalid params: the first parameter must be the controller matrix C of shape (m, n), or (P, m, n) for P "
     "members, got shape (2, 2, 0) and dtype torch.float64"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone(), torch.zeros(2, 3, dtype=F64)),
     dict(model=STACKED),
     "Invalid params: the second parameter must be the bias h of shape (P, 2,) with C's dtype torch.float64, got "
     "shape (2, 3) and dtype torch.float64"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone()), dict(model=STACKED,
                                                                    lr=torch.tensor([0.1, -1.0], dtype=F64)),
     "Invalid learning rate: every member's value must be finite and >= 0.0, got [0.1, -1.0]"),
], ids=lambda x: re.sub(r"\W+", "-", str(x))[:40].strip("-") if isinstance(x, str) else None)
def test_constructor_errors_in_full(params, kwargs, message):
    kwargs = {"model": MODEL, **kwargs}
    with pytest.raises(ValueError) as info:
        TiPI(params, **kwargs)
    assert str(info.value) == message


def test_constructor_accepts_one_motor_one_sensor_and_a_full_covariance_rate():
    """C of shape (1, 2) and (2, 1) are controllers; ε_Σ = 1 is in [0, 1] and makes Σ the batch's ⟨δs_t δs_tᵀ⟩."""
    for m, n in ((1, 2), (2, 1)):
        C, h, model, sensors = problem(m=m, n=n, T=4)
        Cp, hp, opt = make_opt(C, h, model, cov_rate=1.0, lr=2.0)
        for s in sensors:
            opt.step(s)
        rC, rh, rSigma, _ = ref_run(C, h, model, sensors, cov_rate=1.0, lr=2.0)
        np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(opt.state[Cp]["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)


# -- TiPI: the forward model ------------------------------------------------------------------------------------

class _OnlyA:
    def __init__(self):
        self.A = torch.eye(2, dtype=F64)

    def __repr__(self):
        return "OnlyA()"


class _NoBias:
    def __init__(self, A, S):
        self.A, self.S = A, S


@pytest.mark.parametrize(("model", "message"), [
    (_OnlyA(), "Invalid model: OnlyA() (expected an object with attributes A (or V), S (or T) and b, or a "
               "zero-argument callable returning (A, S, b))"),
    (lambda: torch.eye(3, dtype=F64), "Invalid model: it gave 1 matrices, expected (A, S, b) or (A, S)"),
    ((np.eye(2), MODEL[1], MODEL[2]), "model A must be a floating tensor, got ndarray"),
    ((MODEL[0], torch.eye(2, dtype=torch.int64), MODEL[2]), "model S must be a floating tensor, got torch.int64"),
    ((MODEL[0], MODEL[1], torch.tensor([0.0, float("nan")], dtype=F64)), "model b must be finite, found NaN or inf"),
    ((MODEL[0], torch.zeros(2, dtype=F64)), "model S must have shape (2, 2) for C of shape (2, 2), got (2,)"),
], ids=["no-S", "one-matrix", "A-ndarray", "S-int", "b-nan", "S-1d-no-b"])
def test_model_errors_in_full(model, message):
    with pytest.raises(ValueError) as info:
        TiPI(_params(), model=model)
    assert str(info.value) == message


def test_model_without_b_means_b_zero_and_other_dtypes_are_converted(path):
    """An object with A and S only: b = 0 (both paths); a float32 model for a float64 controller is converted
    to float64 (the rule in float64 on the float32 values)."""
    B = 1 if path == "small" else 3
    C, h, (A, S, b), sensors = problem(B=B, T=5)
    for model, ref in (((_NoBias(A, S)), (A, S, 0 * b)), ((A.float(), S.float(), b.float()), None)):
        Cp, hp, opt = make_opt(C, h, model, lr=2.0)
        for s in sensors:
            opt.step(s)
        took(opt, path)
        ref = ref or tuple(x.float().double() for x in (A, S, b))
        rC, rh, rSigma, rxi = ref_run(C, h, ref, sensors, lr=2.0)
        np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(opt.state[Cp]["xi"].numpy(), rxi, rtol=1e-12, atol=1e-14)


def test_missing_b_is_made_in_the_controllers_dtype(monkeypatch):
    """A model (A, S) for a float32 controller under a float64 default dtype: b = 0 is float32 like C, so ξ and
    the other buffers stay float32 (torch path, where a float64 b would promote them)."""
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 0)
    C, h, (A, S, b), sensors = problem(B=2, T=4)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64 if previous == F32 else F32)
    try:
        other = torch.get_default_dtype()
        Cp, hp, opt = make_opt(C.float(), h.float(), (A.float(), S.float()))
        for s in sensors:
            opt.step(s.float())
    finally:
        torch.set_default_dtype(previous)
    assert other != F32
    assert {k: v.dtype for k, v in opt.state[Cp].items() if k != "step"} == dict.fromkeys(
        ("s", "a", "z", "xi", "delta_s", "Sigma"), F32)
    rC, rh, _, rxi = ref_run(C.float(), h.float(), (A.float(), S.float(), 0 * b), [s.float() for s in sensors])
    np.testing.assert_allclose(opt.state[Cp]["xi"].numpy(), rxi, rtol=1e-5, atol=1e-6)


def test_check_finite_false_skips_the_model_test(path):
    """check_finite=False: a model with NaN is accepted at construction and at every step (the NaN propagates)."""
    nan_A = MODEL[0].clone()
    nan_A[0, 1] = float("nan")
    B = 1 if path == "small" else 5
    C, h, opt = make_opt(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), (nan_A, MODEL[1], MODEL[2]),
                     check_finite=False)
    for _ in range(2):
        opt.step(torch.full((B, 2), 0.3, dtype=F64))
    took(opt, path)
    assert bool(torch.isnan(opt.state[C]["xi"][0]).any())
