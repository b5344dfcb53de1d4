"""pitorch.optim.HebbianPI (Eq. 52, 53) against the rule written out in NumPy, for one learner and for stacked
members (their own V, T, rates and dampings); the constructor's and the step's messages in full."""

import numpy as np
import pytest
import torch
from rule_references import F32, F64, I2, full, np_hebbian, t

from pitorch.optim import HebbianPI

# ---- pitorch.optim.hebbian -----------------------------------------------------------------------------------

_VH = np.array([[1.0, 0.4], [-0.3, 0.9]])


_CH = np.array([[0.2, -0.1], [0.3, 0.25]])


_TH = np.array([[0.1, 0.2], [-0.2, 0.05]])


def _hebb_step(C0, s, dtype_s=F64, **kw):
    C = torch.nn.Parameter(t(C0))
    HebbianPI([C], **kw).step(t(s, dtype_s) if isinstance(s, np.ndarray) else s)
    return C.detach().numpy() - C0


def test_hebbian_default_learning_rate():
    """lr defaults to 1e-3: the step is 1e-3 times V⁻¹ ⟨s sᵀ⟩ R."""
    s = np.random.default_rng(20).standard_normal((5, 2))
    np.testing.assert_allclose(_hebb_step(_CH, s, response=t(_VH)), 1e-3 * np_hebbian(_CH, _VH, s), rtol=1e-10)


@pytest.mark.parametrize("backprojection", [True, False])
@pytest.mark.parametrize("damping", [0.0, 0.4])
def test_hebbian_step_with_a_world_and_halves(backprojection, damping):
    """R = V C + T with T given (a tensor, float32, or a callable); N = 6 samples, halves of 3 (N // 2)."""
    s = np.random.default_rng(21).standard_normal((6, 2))
    want = 0.05 * np_hebbian(_CH, _VH, s, damping, backprojection, _TH)
    for world in (t(_TH), lambda: t(_TH)):
        got = _hebb_step(_CH, s, lr=0.05, response=t(_VH), world=world, damping=damping, backprojection=backprojection)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-15)
    T32 = _TH.astype(np.float32)
    got = _hebb_step(_CH, s, lr=0.05, response=t(_VH), world=t(T32, F32), damping=damping,
                     backprojection=backprojection)
    np.testing.assert_allclose(got, 0.05 * np_hebbian(_CH, _VH, s, damping, backprojection, T32.astype(float)),
                               rtol=1e-10, atol=1e-15)


def test_hebbian_two_samples_suffice_for_damping_and_descent_negates():
    """N = 2 (halves of one sample each) is enough for damping; maximize=False negates the step."""
    s = np.array([[0.5, -1.0], [1.5, 0.3]])
    want = 0.1 * np_hebbian(_CH, _VH, s, 0.5)
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH), damping=0.5), want, rtol=1e-10)
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH), damping=0.5, maximize=False), -want,
                               rtol=1e-10)


def test_hebbian_float32_learner_casts_a_float64_world():
    """C, V and s in float32 with a float64 world T: T is used in C's dtype, the step is float32 and equals the
    float64 reference on the float32 values to float32 rounding."""
    s = np.random.default_rng(23).standard_normal((6, 2)).astype(np.float32)
    C = torch.nn.Parameter(t(_CH, F32))
    V32 = _VH.astype(np.float32)
    HebbianPI([C], lr=0.1, response=t(V32, F32), world=t(_TH), damping=0.2).step(t(s, F32))
    assert C.dtype == F32
    want = _CH.astype(np.float32) + 0.1 * np_hebbian(_CH.astype(np.float32).astype(float), V32.astype(float),
                                                     s.astype(float), 0.2, True, _TH.astype(np.float32).astype(float))
    np.testing.assert_allclose(C.detach().numpy(), want, rtol=1e-5, atol=1e-6)


def test_hebbian_sample_shapes_and_dtypes():
    """One sample (n,) is one outer product; (4, 3, 2) is the mean over 12 samples; float32 samples and a float32
    V are used in C's dtype."""
    one = np.array([0.7, -0.2])
    np.testing.assert_allclose(_hebb_step(_CH, one, lr=0.1, response=t(_VH)), 0.1 * np_hebbian(_CH, _VH, one),
                               rtol=1e-10)
    s = np.random.default_rng(22).standard_normal((4, 3, 2))
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH)), 0.1 * np_hebbian(_CH, _VH, s),
                               rtol=1e-10)
    s32 = s.reshape(-1, 2).astype(np.float32)
    np.testing.assert_allclose(_hebb_step(_CH, s32, F32, lr=0.1, response=t(_VH)),
                               0.1 * np_hebbian(_CH, _VH, s32.astype(float)), rtol=1e-10)
    V32 = _VH.astype(np.float32)
    np.testing.assert_allclose(_hebb_step(_CH, s32.astype(float), lr=0.1, response=t(V32, F32)),
                               0.1 * np_hebbian(_CH, V32.astype(float), s32.astype(float)), rtol=1e-10)


_P2 = [torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))]


@pytest.mark.parametrize("kwargs, message", [
    ({"response": I2, "check_finite": "no"}, "Invalid check_finite flag: 'no'"),
    ({}, "Invalid response: HebbianPI needs response=V (a tensor or a callable)"),
    ({"response": I2, "damping": "0.1"}, "Invalid damping: 0.1"),
    ({"response": I2, "damping": True}, "Invalid damping: True"),
    ({"response": I2, "damping": float("inf")}, "Invalid damping: inf"),
    ({"response": I2, "backprojection": 1}, "Invalid backprojection flag: 1"),
    ({"response": I2, "lr": torch.tensor([0.1, -0.1], dtype=F64)},
     "Invalid learning rate: every member's value must be finite and >= 0.0, got [0.1, -0.1]"),
    ({"response": I2, "damping": torch.tensor([-0.5], dtype=F64)},
     "Invalid damping: every member's value must be finite and >= 0.0, got [-0.5]"),
])
def test_hebbian_constructor_errors(kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        HebbianPI(_P2, **kwargs)


@pytest.mark.parametrize("kwargs, s, message", [
    ({"response": "V"}, torch.zeros(3, 2, dtype=F64),
     "response V must be a tensor or a zero-argument callable returning one, got str"),
    ({"response": I2, "world": "T"}, torch.zeros(3, 2, dtype=F64),
     "world T must be a tensor or a zero-argument callable returning one, got str"),
    ({"response": I2, "world": torch.eye(3, dtype=F64)}, torch.zeros(3, 2, dtype=F64),
     "world T must have shape (2, 2), got (3, 3)"),
    ({"response": I2}, torch.zeros(5, 3, dtype=F64), "s must be a tensor of shape (..., 2), got (5, 3)"),
    ({"response": I2}, [[0.0, 1.0]], "s must be a tensor of shape (..., 2), got list"),
    ({"response": I2}, torch.tensor([[0.0, float("inf")]], dtype=F64),
     "s must be finite, found NaN or inf in the sensor batch"),
])
def test_hebbian_step_errors(kwargs, s, message):
    with pytest.raises(ValueError, match=full(message)):
        HebbianPI([torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))], **kwargs).step(s)


class TestHebbianMembers:
    """Members (a leading P): C (P, m, n), V (P, n, m), T (P, n, n), s (P, B, n), with P = 3, m = 2, n = 3 (tall V:
    least squares), B = 6 (halves of 3): each member's step is the NumPy reference on its own values."""

    P, m, n, B = 3, 2, 3, 6
    rng = np.random.default_rng(30)
    C0 = 0.3 * rng.standard_normal((P, m, n))
    V = np.eye(n, m) + 0.3 * rng.standard_normal((P, n, m))
    T = 0.2 * rng.standard_normal((P, n, n))
    s = rng.standard_normal((P, B, n))

    def run(self, lr, damping, backprojection=True, maximize=True, world=True, s_dtype=F64, v_dtype=F64):
        C = torch.nn.Parameter(t(self.C0))
        opt = HebbianPI([C], lr=lr, response=t(self.V.astype(np.float32) if v_dtype == F32 else self.V, v_dtype),
                        world=t(self.T) if world else None, damping=damping, backprojection=backprojection,
                        maximize=maximize)
        s = self.s.astype(np.float32) if s_dtype == F32 else self.s
        opt.step(t(s, s_dtype))
        return C.detach().numpy() - self.C0

    def want(self, lrs, dampings, backprojection=True, sign=1.0, world=True, s32=False, v32=False):
        out = []
        for p in range(self.P):
            s = self.s[p].astype(np.float32).astype(float) if s32 else self.s[p]
            V = self.V[p].astype(np.float32).astype(float) if v32 else self.V[p]
            out.append(sign * lrs[p] * np_hebbian(self.C0[p], V, s, dampings[p], backprojection,
                                                  self.T[p] if world else None))
        return np.stack(out)

    @pytest.mark.parametrize("backprojection", [True, False])
    def test_per_member_rates_and_dampings(self, backprojection):
        lrs, damps = [0.01, 0.02, 0.05], [0.0, 0.3, 0.5]
        got = self.run(t(lrs), t(damps), backprojection)
        np.testing.assert_allclose(got, self.want(lrs, damps, backprojection), rtol=1e-10, atol=1e-15)

    def test_one_rate_one_damping_descent_and_no_world(self):
        got = self.run(0.02, 0.4, maximize=False, world=False)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.4] * 3, sign=-1.0, world=False), rtol=1e-10,
                                   atol=1e-15)
        got = self.run(t([0.01, 0.02, 0.05]), 0.0, maximize=False)
        np.testing.assert_allclose(got, self.want([0.01, 0.02, 0.05], [0.0] * 3, sign=-1.0), rtol=1e-10, atol=1e-15)

    def test_float32_samples_and_response(self):
        got = self.run(0.02, 0.3, s_dtype=F32)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.3] * 3, s32=True), rtol=1e-10, atol=1e-15)
        got = self.run(0.02, 0.3, v_dtype=F32)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.3] * 3, v32=True), rtol=1e-10, atol=1e-15)

    def test_float32_stack_casts_a_float64_world(self):
        """C, V, s of the stack in float32 with a float64 T: T is used in C's dtype."""
        f = np.float32
        C = torch.nn.Parameter(t(self.C0.astype(f), F32))
        HebbianPI([C], lr=0.1, response=t(self.V.astype(f), F32), world=t(self.T), damping=0.2,
                  ).step(t(self.s.astype(f), F32))
        assert C.dtype == F32
        for p in range(self.P):
            c0, v, s = (a.astype(f).astype(float) for a in (self.C0[p], self.V[p], self.s[p]))
            want = c0 + 0.1 * np_hebbian(c0, v, s, 0.2, True, self.T[p].astype(f).astype(float))
            np.testing.assert_allclose(C[p].detach().numpy(), want, rtol=1e-5, atol=1e-6)

    def test_two_samples_suffice_for_damping(self):
        s = self.rng.standard_normal((self.P, 2, self.n))
        C = torch.nn.Parameter(t(self.C0))
        HebbianPI([C], lr=0.1, response=t(self.V), damping=t([0.2, 0.3, 0.4])).step(t(s))
        for p in range(self.P):
            np.testing.assert_allclose(C[p].detach().numpy() - self.C0[p],
                                       0.1 * np_hebbian(self.C0[p], self.V[p], s[p], [0.2, 0.3, 0.4][p]), rtol=1e-10)

    def err(self, message, s=None, response=None, world=None, damping=0.0):
        C = torch.nn.Parameter(t(self.C0))
        opt = HebbianPI([C], lr=0.1, response=t(self.V) if response is None else response, world=world,
                        damping=damping)
        with pytest.raises(ValueError, match=full(message)):
            opt.step(t(self.s) if s is None else s)

    def test_errors_name_the_argument(self):
        self.err("response V must be a tensor or a zero-argument callable returning one, got str", response="V")
        self.err("response V must have shape (3, 3, 2) for C of shape (3, 2, 3), got (3, 2)", response=t(self.V[0]))
        self.err("response V must have shape (3, 3, 2) for C of shape (3, 2, 3), got (2, 3, 2)",
                 response=t(self.V[:2]))
        self.err("world T must be a tensor or a zero-argument callable returning one, got str", world="T")
        self.err("world T must have shape (3, 3, 3), got (3, 3)", world=t(self.T[0]))
        self.err("world T must have shape (3, 3, 3), got (2, 3, 3)", world=t(self.T[:2]))
        self.err("s must be a tensor of shape (3, B, 3), got list", s=[[0.0]])
        self.err("s must be a tensor of shape (3, B, 3), got (3, 3)", s=torch.zeros(3, 3, dtype=F64))
        self.err("s must be a tensor of shape (3, B, 3), got (2, 6, 3)", s=torch.zeros(2, 6, 3, dtype=F64))
        self.err("s must be a tensor of shape (3, B, 3), got (3, 6, 2)", s=torch.zeros(3, 6, 2, dtype=F64))
        bad = t(self.s)
        bad[1, 2, 0] = float("nan")
        self.err("s must be finite, found NaN or inf in the sensor batch", s=bad)
        self.err("damping > 0 needs at least 2 samples per step, got 1", s=t(self.s[:, :1]), damping=0.1)
