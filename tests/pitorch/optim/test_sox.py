"""pitorch.optim.Sox (homeokinesis): against an independent NumPy reading of its equations, its direction against
finite differences of the time-loop error, descent, members, state, and its error messages."""

import math

import numpy as np
import pytest
import torch
from lpz_port import sox_step

from pitorch.optim import Sox, sox_direction
from pitorch.optim.sox import loop_pinv_solves

F64 = torch.float64


def _problem(n=3, m=2, B=1, seed=0, scale=0.6):
    g = torch.Generator().manual_seed(seed)

    def r(*shape, s=scale):
        return s * torch.randn(*shape, dtype=F64, generator=g)

    return dict(C=torch.eye(m, n, dtype=F64) + r(m, n, s=0.3), h=r(m, s=0.1),
                A=torch.eye(n, m, dtype=F64) + r(n, m, s=0.2),
                S=0.05 * torch.eye(n, dtype=F64) + r(n, n, s=0.05), b=r(n, s=0.05), x=r(B, n), y=torch.tanh(r(B, m)),
                x_next=r(B, n))


@pytest.mark.parametrize("log_error", [False, True])
@pytest.mark.parametrize("seed,n,m", [(0, 3, 2), (1, 2, 2), (2, 4, 3), (3, 2, 1)])
def test_step_equals_a_numpy_reading_of_the_equations(seed, n, m, log_error):
    p = _problem(n, m, seed=seed)
    C, h = torch.nn.Parameter(p["C"].clone()), torch.nn.Parameter(p["h"].clone())
    kw = dict(sense=0.7, damping=1e-3, native=1.2, log_error=log_error, clip=0.05)
    opt = Sox([C, h], lr=0.3, model=(p["A"], p["S"], p["b"]), **kw)
    E = opt.step(p["x"], p["y"], p["x_next"])
    ref_C, ref_h, ref_E = sox_step(*(p[k].numpy() for k in ("C", "h", "A", "S", "b")), p["x"][0].numpy(),
                                         p["y"][0].numpy(), p["x_next"][0].numpy(), eps=0.3, **kw)
    np.testing.assert_allclose(C.detach().numpy(), ref_C, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.detach().numpy(), ref_h, rtol=1e-10, atol=1e-13)
    assert float(E) == pytest.approx(ref_E, rel=1e-10)


def _loop_error(C, h, p):
    """E = ‖L(C, h)⁺ ξ‖² with ξ the model's error at the current model (independent of C, h)."""
    xi = p["x_next"][0] - (p["A"] @ p["y"][0] + p["S"] @ p["x"][0] + p["b"])
    gp = 1 - torch.tanh(C @ p["x"][0] + h) ** 2
    L = p["A"] @ torch.diag(gp) @ C + p["S"]
    v = torch.linalg.solve(L, xi)
    return float(v @ v)


@pytest.mark.parametrize("seed,n,m", [(0, 3, 3), (1, 2, 2), (4, 4, 4)])
def test_direction_is_minus_half_the_gradient_of_the_time_loop_error(seed, n, m):
    """With ξ held fixed and sense = 1: dC = −½ ∂E/∂C and dh = −½ ∂E/∂h, by central differences."""
    p = _problem(n, m, seed=seed)
    dC, dh, E = sox_direction(p["C"], p["h"], p["A"], p["S"], p["b"], p["x"], p["y"], p["x_next"])
    assert float(E[0]) == pytest.approx(_loop_error(p["C"], p["h"], p), rel=1e-12)
    eps = 1e-6
    fd_C = torch.zeros(m, n, dtype=F64)
    for i in range(m):
        for j in range(n):
            up, down = p["C"].clone(), p["C"].clone()
            up[i, j] += eps
            down[i, j] -= eps
            fd_C[i, j] = (_loop_error(up, p["h"], p) - _loop_error(down, p["h"], p)) / (2 * eps)
    fd_h = torch.zeros(m, dtype=F64)
    for i in range(m):
        up, down = p["h"].clone(), p["h"].clone()
        up[i] += eps
        down[i] -= eps
        fd_h[i] = (_loop_error(p["C"], up, p) - _loop_error(p["C"], down, p)) / (2 * eps)
    torch.testing.assert_close(dC[0], -0.5 * fd_C, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(dh[0], -0.5 * fd_h, rtol=1e-6, atol=1e-8)


def test_a_small_step_descends_the_time_loop_error():
    p = _problem(3, 3, seed=5)
    C, h = torch.nn.Parameter(p["C"].clone()), torch.nn.Parameter(p["h"].clone())
    before = _loop_error(p["C"], p["h"], p)
    opt = Sox([C, h], lr=1e-3, model=(p["A"], p["S"], p["b"]), damping=0.0, clip=math.inf)
    opt.step(p["x"], p["y"], p["x_next"])
    after = _loop_error(C.detach(), h.detach(), p)
    assert after < before


def test_sense_other_than_one_bends_the_step_away_from_the_gradient():
    p = _problem(3, 3, seed=6)
    exact = sox_direction(p["C"], p["h"], p["A"], p["S"], p["b"], p["x"], p["y"], p["x_next"], sense=1.0)[0]
    bent = sox_direction(p["C"], p["h"], p["A"], p["S"], p["b"], p["x"], p["y"], p["x_next"], sense=3.0)[0]
    cos = float((exact * bent).sum() / (exact.norm() * bent.norm()))
    assert cos < 1 - 1e-6


def test_batch_steps_are_the_row_means_before_the_clip():
    p = _problem(3, 2, B=4, seed=7)
    C, h = torch.nn.Parameter(p["C"].clone()), torch.nn.Parameter(p["h"].clone())
    opt = Sox([C, h], lr=0.2, model=(p["A"], p["S"], p["b"]), damping=0.0, clip=0.01, log_error=True)
    opt.step(p["x"], p["y"], p["x_next"])
    dC, dh, E = sox_direction(p["C"], p["h"], p["A"], p["S"], p["b"], p["x"], p["y"], p["x_next"])
    w = 0.1 / (E + 0.001)
    torch.testing.assert_close(C.detach() - p["C"], (0.2 * (w[:, None, None] * dC).mean(0)).clamp(-0.01, 0.01))
    torch.testing.assert_close(h.detach() - p["h"], (0.2 * (w[:, None] * dh).mean(0)).clamp(-0.01, 0.01))


def test_members_equal_their_single_runs():
    """P = 3 learners stacked, each with its own model and rate, step as three separate optimizers do."""
    probs = [_problem(3, 2, B=2, seed=10 + k) for k in range(3)]
    lrs = [0.1, 0.3, 0.05]
    singles = []
    for p, lr in zip(probs, lrs, strict=True):
        C, h = torch.nn.Parameter(p["C"].clone()), torch.nn.Parameter(p["h"].clone())
        Sox([C, h], lr=lr, model=(p["A"], p["S"], p["b"]), log_error=True).step(p["x"], p["y"], p["x_next"])
        singles.append((C.detach(), h.detach()))

    def stack(k):
        return torch.stack([p[k] for p in probs])

    C, h = torch.nn.Parameter(stack("C")), torch.nn.Parameter(stack("h"))
    opt = Sox([C, h], lr=torch.tensor(lrs, dtype=F64), model=(stack("A"), stack("S"), stack("b")), log_error=True)
    E = opt.step(stack("x"), stack("y"), stack("x_next"))
    assert E.shape == (3,)
    for k, (Ck, hk) in enumerate(singles):
        torch.testing.assert_close(C.detach()[k], Ck, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(h.detach()[k], hk, rtol=1e-12, atol=1e-14)


def test_pinv_solves_equal_moore_penrose_and_survive_a_singular_loop():
    g = torch.Generator().manual_seed(3)
    L = torch.randn(5, 4, 4, dtype=F64, generator=g)
    xi = torch.randn(5, 4, dtype=F64, generator=g)
    v, chi = loop_pinv_solves(L, xi)
    Lp = torch.linalg.pinv(L)
    torch.testing.assert_close(v, (Lp @ xi[..., None])[..., 0])
    torch.testing.assert_close(chi, (Lp.mT @ v[..., None])[..., 0])
    singular = torch.zeros(1, 3, 3, dtype=F64)
    singular[0, 0, 0] = 1.0
    v, chi = loop_pinv_solves(singular, torch.ones(1, 3, dtype=F64))
    assert bool(torch.isfinite(v).all() and torch.isfinite(chi).all())


def test_state_dict_round_trip():
    p = _problem(3, 2, seed=8)
    C, h = torch.nn.Parameter(p["C"].clone()), torch.nn.Parameter(p["h"].clone())
    opt = Sox([C, h], lr=0.2, model=(p["A"], p["S"], p["b"]))
    opt.step(p["x"], p["y"], p["x_next"])
    other = Sox([torch.nn.Parameter(C.detach().clone()), torch.nn.Parameter(h.detach().clone())],
                model=(p["A"], p["S"], p["b"]))
    other.load_state_dict(opt.state_dict())
    assert other.param_groups[0]["lr"] == 0.2
    assert list(other.state.values())[0]["step"] == 1


def _params():
    return [torch.nn.Parameter(torch.eye(2, 3, dtype=F64)), torch.nn.Parameter(torch.zeros(2, dtype=F64))]


MODEL = (torch.eye(3, 2, dtype=F64), torch.zeros(3, 3, dtype=F64), torch.zeros(3, dtype=F64))


@pytest.mark.parametrize("kwargs,message", [
    ({"lr": -1.0}, "Invalid learning rate: -1.0"),
    ({"sense": -0.5}, "Invalid sense"),
    ({"damping": float("nan")}, "Invalid damping"),
    ({"clip": 0.0}, "Invalid clip"),
    ({"log_error": 1}, "Invalid log_error flag"),
    ({"model": None}, "Invalid model: Sox needs model="),
    ({"model": (torch.eye(2, dtype=F64), torch.zeros(3, 3, dtype=F64), torch.zeros(3, dtype=F64))},
     r"model A must have shape \(3, 2\)"),
    ({"lr": torch.tensor([0.1, 0.2], dtype=F64)}, "one rate per member needs C of shape"),
])
def test_invalid_arguments_are_named(kwargs, message):
    args = {"model": MODEL} | kwargs
    with pytest.raises(ValueError, match=message):
        Sox(_params(), **args)


def test_invalid_params_and_batches_are_named():
    with pytest.raises(ValueError, match=r"Sox needs params=\[C, h\]"):
        Sox(_params()[:1], model=MODEL)
    opt = Sox(_params(), model=MODEL)
    x, y = torch.zeros(1, 3, dtype=F64), torch.zeros(1, 2, dtype=F64)
    with pytest.raises(ValueError, match=r"Invalid y: expected a tensor of shape \(B, 2\)"):
        opt.step(x, torch.zeros(1, 3, dtype=F64), x)
    with pytest.raises(ValueError, match="Invalid x_next: it must be finite"):
        opt.step(x, y, torch.full((1, 3), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="same number of rows"):
        opt.step(x, y, torch.zeros(2, 3, dtype=F64))
