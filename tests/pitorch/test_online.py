"""pitorch.online.OnlineGaussianPI against the beta-weighted moments written out in NumPy, for one learner and
for members; its state, its inputs and its messages in full."""

import numpy as np
import pytest
import torch
from estimator_references import F32, F64, full, weighted_moments

from pitorch.online import OnlineGaussianPI

# ================================================================================ OnlineGaussianPI

def test_online_constructor_messages():
    """decay must be a real number in [0, 1] (a bool is not one); members an integer >= 1."""
    for bad in (True, "0.5"):
        with pytest.raises(ValueError, match=full(f"decay must be a number in [0, 1], got {bad!r}")):
            OnlineGaussianPI(2, decay=bad)
    with pytest.raises(ValueError, match=full("members must be an integer >= 1, got 0")):
        OnlineGaussianPI(2, members=0)


@pytest.mark.parametrize("members", [None, 4])
def test_online_new_estimator_has_an_empty_history(members):
    """Before the first update the history holds no batch: shape (τ, 0, n), or (τ, P, 0, n) for a population,
    and the moments are zero."""
    est = OnlineGaussianPI(2, tau=3, members=members)
    lead = () if members is None else (members,)
    assert est.history.shape == (3, *lead, 0, 2)
    assert est.history_mean.shape == (3, *lead, 2) and est.history_cov.shape == (3, *lead, 2, 2)
    assert est.mean.shape == (*lead, 4) and est.cov.shape == (*lead, 4, 4)
    assert not est.mean.any() and not est.cov.any()


def test_online_update_messages():
    """A non-floating batch is named by its dtype (a tensor) or its type (anything else); an empty batch by its
    shape; a population's batch of another B by the old B and the new shape."""
    est = OnlineGaussianPI(2)
    with pytest.raises(ValueError, match=full("s must be a floating tensor of shape (B, 2), got torch.int64")):
        est.update(torch.zeros(3, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=full("s must be a floating tensor of shape (B, 2), got list")):
        est.update([[0.0, 1.0]])
    with pytest.raises(ValueError, match=full("s must have shape (B, 2) with B >= 1, got shape (0, 2)")):
        est.update(torch.zeros(0, 2, dtype=F64))
    pop = OnlineGaussianPI(2, members=3)
    pop.update(torch.zeros(3, 4, 2, dtype=F64))
    with pytest.raises(ValueError, match=full("s must keep the batch size of the earlier updates, B = 4, got "
                                               "shape (3, 5, 2) (call reset() to start over)")):
        pop.update(torch.zeros(3, 5, 2, dtype=F64))


@pytest.mark.parametrize("B", [3, 1025])   # B = 3: NumPy backend, B = 1025: torch (pitorch.small.SMALL_ROWS = 1024)
@pytest.mark.parametrize("members", [None, 2])
def test_online_float32_batches_are_accumulated_in_the_module_dtype(B, members):
    """float32 batches fed to a float64 estimator: the moments are the β-weighted ones of the same values in
    float64 (to 1e-12; accumulating in float32 would be off by ~1e-8)."""
    T, n, tau, decay = 12, 2, 2, 0.8
    P = 1 if members is None else members
    rng = np.random.default_rng(6 + B)
    s32 = torch.tensor(rng.standard_normal((T, P, B, n)).cumsum(0) + 3.0, dtype=F32)
    est = OnlineGaussianPI(n, tau=tau, decay=decay, members=members)
    for t in range(T):
        est.update(s32[t, 0] if members is None else s32[t])
    for p in range(P):
        mean, cov = weighted_moments(s32[:, p].double().numpy(), tau, decay)
        got_mean, got_cov = (est.mean, est.cov) if members is None else (est.mean[p], est.cov[p])
        np.testing.assert_allclose(got_mean.numpy(), mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_cov.numpy(), cov, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("B", [3, 6])
@pytest.mark.parametrize("members", [None, 2])
def test_online_buffers_on_another_device_take_cpu_batches(B, members):
    """An estimator made on another device (here ``meta``, which every op must be placed on explicitly) is fed
    CPU batches, small (B = 3) and not: each batch is moved to the buffers' device, which the moments and the
    value keep."""
    est = OnlineGaussianPI(2, tau=2, device="meta", members=members)
    lead = () if members is None else (members,)
    g = torch.Generator().manual_seed(B)
    for _ in range(6):
        est.update(torch.randn(*lead, B, 2, dtype=F64, generator=g))
    assert est.steps == 6 and est.batch_size == B
    assert est.cov.device.type == est.history.device.type == "meta" and est.history.shape == (2, *lead, B, 2)
    value = est.value()
    assert value.device.type == "meta" and value.shape == lead and value.dtype == F64


@pytest.mark.parametrize("where", ["x", "y"])
def test_online_value_is_zero_where_one_marginal_is_singular(where):
    """A sensor constant in the s_{t−τ} block only (or the s_t block only) of the moments: value() is 0, as
    documented, though the other block is regular."""
    rng = np.random.default_rng(7)
    T, B = 12, 5
    s = rng.standard_normal((T, B, 2))
    s[:, :, 1] = 0.0
    s[-1 if where == "x" else 0, :, 1] = rng.standard_normal(B)    # seen in y = s_t only (resp. x only)
    est = OnlineGaussianPI(2, decay=1.0)
    for t in range(T):
        est.update(torch.tensor(s[t]))
    _, cov = weighted_moments(s, 1, 1.0)
    blocks = (cov[:2, :2], cov[2:, 2:]) if where == "x" else (cov[2:, 2:], cov[:2, :2])
    assert np.linalg.matrix_rank(blocks[0]) == 1 and np.linalg.matrix_rank(blocks[1]) == 2
    assert est.ready and est.value().item() == 0.0


def test_online_members_a_poisoned_member_leaves_the_others_alone():
    """A NaN in one member's batch poisons that member's moments only: the other members' values are those of
    a separate estimator fed their rows."""
    g = torch.Generator().manual_seed(8)
    s = torch.randn(20, 3, 5, 2, dtype=F64, generator=g)
    s[..., 1] += 0.7 * torch.roll(s[..., 0], 1, 0)
    s[4, 0, 2, 1] = float("nan")
    pop = OnlineGaussianPI(2, decay=0.9, members=3)
    singles = [OnlineGaussianPI(2, decay=0.9) for _ in range(3)]
    for t in range(20):
        pop.update(s[t])
        for p in (1, 2):
            singles[p].update(s[t, p])
    values = pop.value()
    for p in (1, 2):
        assert values[p].item() == pytest.approx(singles[p].value().item(), rel=1e-12)
        assert values[p].item() > 0.05


def test_online_state_dict_without_history_reports_it_missing():
    """load_state_dict(strict=False) of a state without the history buffer lists it as missing (it does not fail
    looking it up) and loads the rest."""
    src = OnlineGaussianPI(2, decay=0.9)
    g = torch.Generator().manual_seed(9)
    for _ in range(6):
        src.update(torch.randn(5, 2, dtype=F64, generator=g))
    state = {k: v for k, v in src.state_dict().items() if k != "history"}
    dst = OnlineGaussianPI(2, decay=0.9)
    result = dst.load_state_dict(state, strict=False)
    assert result.missing_keys == ["history"] and result.unexpected_keys == []
    assert torch.equal(dst.cov, src.cov) and dst.steps == 6


def test_online_population_state_into_a_single_estimator_is_refused_on_the_moments_only():
    """A population's state (P = 3, B = 2 = n) loaded into a single estimator: torch's size check refuses the
    moments of another shape; the history, whose batch axis is data-dependent, is taken in the saved shape and
    is not reported."""
    pop = OnlineGaussianPI(2, tau=1, members=3)
    g = torch.Generator().manual_seed(10)
    for _ in range(4):
        pop.update(torch.randn(3, 2, 2, dtype=F64, generator=g))
    with pytest.raises(RuntimeError) as info:
        OnlineGaussianPI(2, tau=1).load_state_dict(pop.state_dict())
    message = str(info.value)
    assert "size mismatch for mean" in message and "size mismatch for cov" in message
    assert "size mismatch for history:" not in message


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_online_keeps_the_backend_it_was_set_to_through_reset_load_and_move(impl):
    """set_impl (the training loop's one choice) holds through reset(), load_state_dict() and .to(): a resumed run
    must take the backend of the uninterrupted one, not re-choose by the batch (which would say NumPy at B = 1).
    Found in review: the estimate had re-chosen on a load, and a resumed overactuated run (m = 200 motors, so torch
    for every piece) then moved its PI estimate to NumPy."""
    g = torch.Generator().manual_seed(2)
    est = OnlineGaussianPI(2, tau=1, members=1)
    est.set_impl(impl)
    for _ in range(5):
        est.update(torch.randn(1, 1, 2, dtype=F64, generator=g))
    assert est.impl == impl and est._numpy is (impl == "numpy")
    other = OnlineGaussianPI(2, tau=1, members=1)
    other.set_impl(impl)
    other.load_state_dict(est.state_dict())
    est.reset()
    est.to(F64)
    for e in (est, other):
        e.update(torch.randn(1, 1, 2, dtype=F64, generator=g))
        assert e.impl == impl and e._numpy is (impl == "numpy")
    fresh = OnlineGaussianPI(2, tau=1, members=1)
    assert fresh.impl is None
    fresh.update(torch.zeros(1, 1, 2, dtype=F64))
    assert fresh.impl == "numpy"                     # alone: the batch's rule (one small learner on the CPU)
