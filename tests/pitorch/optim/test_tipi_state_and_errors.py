"""pitorch.optim.TiPI: state_dict round trips and resumes, and its errors named in full."""

import copy
import io
import re

import numpy as np
import pytest
import torch
from tipi_problem import A0, C0, F64, H0, INF, S0, SIGMA0, make_buffers, make_opt, sensor_sequence

from pitorch.optim.tipi import TiPI, g_prime, tipi_update

# -- state_dict -------------------------------------------------------------------------------------------------------

def test_state_dict_round_trip_is_bit_identical():
    seq = sensor_sequence(14, 5)
    C, h, opt = make_opt(3, cov_rate=0.05)
    for s in seq[:7]:
        opt.step(s)
    saved = copy.deepcopy(opt.state_dict())
    C_saved, h_saved = C.detach().clone(), h.detach().clone()
    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)
    assert set(saved["state"][0]) == {"step", "s", "a", "z", "xi", "Sigma", "delta_s"}
    for s in seq[7:]:
        opt.step(s)

    for source in ("deepcopy", "torch.save"):
        C2 = torch.nn.Parameter(C_saved.clone())
        h2 = torch.nn.Parameter(h_saved.clone())
        opt2 = TiPI([C2, h2], model=opt.model, tau=2)               # tau comes back from the state dict
        if source == "deepcopy":
            opt2.load_state_dict(copy.deepcopy(saved))
        else:
            buf.seek(0)
            opt2.load_state_dict(torch.load(buf, weights_only=True))
        assert opt2.param_groups[0]["tau"] == 3
        for s in seq[7:]:
            opt2.step(s)
        assert torch.equal(C2, C) and torch.equal(h2, h)
        for key, value in opt.state[C].items():
            assert torch.equal(opt2.state[C2][key], value), key


# -- errors -----------------------------------------------------------------------------------------------------------

def _params():
    return [torch.nn.Parameter(torch.tensor(C0, dtype=F64)), torch.nn.Parameter(torch.tensor(H0, dtype=F64))]


MODEL = (torch.tensor(A0, dtype=F64), torch.tensor(S0, dtype=F64), torch.zeros(2, dtype=F64))


CONSTRUCTOR_ERRORS = [
    (dict(lr=-1.0), "Invalid learning rate: -1.0"),
    (dict(tau=1), "Invalid tau: 1"),
    (dict(tau=2.0), "Invalid tau: 2.0"),
    (dict(tau=True), "Invalid tau: True"),
    (dict(sense=-1.0), "Invalid sense: -1.0"),
    (dict(damping=-1e-5), "Invalid damping: -1e-05"),
    (dict(native=INF), "Invalid native: inf"),
    (dict(metric=1), "Invalid metric flag: 1"),
    (dict(cov_rate=1.5), r"Invalid cov_rate: 1.5 \(expected a number in \[0, 1\]\)"),
    (dict(cov_rate=-0.1), "Invalid cov_rate: -0.1"),
    (dict(bias_factor=float("nan")), "Invalid bias_factor: nan"),
    (dict(clip_C=0.0), "Invalid clip_C: 0.0"),
    (dict(clip_delta=-0.1), "Invalid clip_delta: -0.1"),
    (dict(model=None), "Invalid model: TiPI needs model="),
    (dict(model=3), "Invalid model: 3"),
    (dict(model=lambda: (MODEL[0],)), "Invalid model: it gave 1 matrices"),
    (dict(model=(torch.eye(3, 2, dtype=F64), MODEL[1], MODEL[2])), r"model A must have shape \(2, 2\)"),
    (dict(model=(MODEL[0], torch.eye(3, dtype=F64), MODEL[2])), r"model S must have shape \(2, 2\)"),
    (dict(model=(MODEL[0], MODEL[1], torch.zeros(3, dtype=F64))), r"model b must have shape \(2,\)"),
    (dict(model=(MODEL[0] * float("nan"), MODEL[1], MODEL[2])), "model A must be finite"),
    (dict(model=(np.eye(2), MODEL[1], MODEL[2])), "model A must be a floating tensor"),
]


# plain ids (letters, digits, '-'): a node id with a backslash or a space cannot be passed back to pytest as it is
# (mutmut, `pytest 'file::test[id]'`)
@pytest.mark.parametrize(("kwargs", "match"), CONSTRUCTOR_ERRORS,
                         ids=[re.sub(r"\W+", "-", m).strip("-") for _, m in CONSTRUCTOR_ERRORS])
def test_constructor_errors(kwargs, match):
    kwargs = {"model": MODEL, **kwargs}
    with pytest.raises(ValueError, match=match):
        TiPI(_params(), **kwargs)


@pytest.mark.parametrize(("params", "match"), [
    (lambda C, h: [C], r"Invalid params: TiPI needs params=\[C, h\]"),
    (lambda C, h: [h, C], "the first parameter must be the controller matrix C"),
    (lambda C, h: [C, torch.nn.Parameter(torch.zeros(3, dtype=F64))], r"the second parameter must be the bias h"),
    (lambda C, h: [{"params": [C]}, {"params": [h]}], "one group"),
])
def test_params_errors(params, match):
    with pytest.raises(ValueError, match=match):
        TiPI(params(*_params()), model=MODEL)


@pytest.mark.parametrize(("s", "a", "match"), [
    (torch.zeros(4, 3, dtype=F64), None, r"Invalid s: expected a tensor of shape \(B, 2\), got \(4, 3\)"),
    (torch.zeros(2, dtype=F64), None, r"Invalid s: expected a tensor of shape \(B, 2\), got \(2,\)"),
    ([[0.0, 0.0]], None, "Invalid s: expected a tensor of shape .* got list"),
    (torch.tensor([[0.0, float("nan")]], dtype=F64), None, "Invalid s: it must be finite"),
    (torch.zeros(1, 2, dtype=F64), torch.zeros(2, 2, dtype=F64), r"Invalid a: expected a tensor of shape \(1, 2\)"),
    (torch.zeros(1, 2, dtype=F64), torch.ones(1, 2, dtype=F64), r"Invalid a: it differs from tanh\(C s \+ h\)"),
])
def test_step_errors(s, a, match):
    opt = TiPI(_params(), model=MODEL)
    with pytest.raises(ValueError, match=match):
        opt.step(s, a)


def test_step_checks_the_model_every_step():
    A = MODEL[0].clone()
    opt = TiPI(_params(), model=lambda: (A, MODEL[1], MODEL[2]))
    A[0, 0] = float("inf")
    with pytest.raises(ValueError, match="model A must be finite"):
        opt.step(torch.zeros(1, 2, dtype=F64))


def test_tipi_update_errors():
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    s, a, z, xi = make_buffers(2)
    Sigma = torch.tensor(SIGMA0, dtype=F64)
    with pytest.raises(ValueError, match="tau >= 2"):
        tipi_update(*T, s[:1], a[:1], z[:1], xi[:1], Sigma)
    with pytest.raises(ValueError, match=r"A must be a tensor of shape \(2, 2\)"):
        tipi_update(T[0], T[1], torch.eye(3, dtype=F64), T[3], s, a, z, xi, Sigma)
    with pytest.raises(ValueError, match=r"xi must be a tensor of shape \(2, 1, 2\)"):
        tipi_update(*T, s, a, z, xi[:, :, :1], Sigma)


def test_g_prime_is_kept_away_from_zero():
    z = torch.tensor([0.0, 1.0, 50.0], dtype=F64)
    torch.testing.assert_close(g_prime(z), 1.05 - torch.tanh(z) ** 2)
    assert float(g_prime(z).min()) == pytest.approx(0.05)
