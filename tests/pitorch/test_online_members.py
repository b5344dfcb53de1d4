"""pitorch.online.OnlineGaussianPI with members against separate estimators and the beta-weighted moments."""

import pytest
import torch

# --- pitorch.estimators ------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau, decay", [(1, 1.0), (2, 0.9)])
def test_online_gaussian_pi_members_equal_independent_estimators(tau, decay):
    """OnlineGaussianPI(members=P) against P separate OnlineGaussianPI, each fed its member's rows (the single
    estimator is itself checked against the batch estimate and the β^age-weighted covariance in
    tests/pitorch/test_estimators.py): the same moments and values, for a float32 input converted to the module's
    float64, before and after a state_dict round trip into a fresh estimator (whose history starts empty)."""
    from pitorch import OnlineGaussianPI
    P, B, n, T = 3, 5, 2, 14
    g = torch.Generator().manual_seed(tau)
    data = torch.randn(T, P, B, n, dtype=torch.float64, generator=g)
    data[..., 1] += 0.6 * torch.roll(data[..., 0], 1, 0)
    pop = OnlineGaussianPI(n, tau=tau, decay=decay, members=P)
    singles = [OnlineGaussianPI(n, tau=tau, decay=decay) for _ in range(P)]
    for t in range(T):
        pop.update(data[t].to(torch.float32))
        for p in range(P):
            singles[p].update(data[t, p].to(torch.float32).double())
    fresh = OnlineGaussianPI(n, tau=tau, decay=decay, members=P)
    fresh.load_state_dict(pop.state_dict())
    for est in (pop, fresh):
        assert est.steps == T and est.batch_size == B and est.history.shape == (tau, P, B, n)
        for p in range(P):
            torch.testing.assert_close(est.cov[p], singles[p].cov, rtol=1e-12, atol=1e-14)
            torch.testing.assert_close(est.mean[p], singles[p].mean, rtol=1e-12, atol=1e-14)
            assert float(est.value()[p]) == pytest.approx(float(singles[p].value()), rel=1e-10)
    extra = pop.get_extra_state()
    assert extra == {"steps": T, "batch_size": B, "n": n, "tau": tau, "members": P}
    nxt = torch.randn(P, B, n, dtype=torch.float64, generator=g)
    pop.update(nxt)
    fresh.update(nxt)
    torch.testing.assert_close(fresh.cov, pop.cov, rtol=1e-13, atol=1e-15)


def test_online_gaussian_pi_members_shape_errors():
    """The members' input check against the messages written out (the single learner's, with the leading P): the
    shape (P, B, n) it needs and what it got (a shape, or the type of a non-tensor), for each axis that can be
    wrong."""
    from pitorch import OnlineGaussianPI
    est = OnlineGaussianPI(2, members=3)
    want = "s must have shape (P = 3, B, 2) with B >= 1, got shape "
    for bad, got in [(torch.zeros(3, 4), "(3, 4)"), (torch.zeros(2, 4, 2), "(2, 4, 2)"),
                     (torch.zeros(3, 4, 1), "(3, 4, 1)"), (torch.zeros(3, 0, 2), "(3, 0, 2)"),
                     (torch.zeros(3, 4, 2, 1), "(3, 4, 2, 1)")]:
        with pytest.raises(ValueError) as info:
            est.update(bad)
        assert str(info.value) == want + got
    with pytest.raises(ValueError) as info:
        est.update([[0.0]])
    assert str(info.value) == "s must be a floating tensor of shape (P = 3, B, 2), got list"
    est.update(torch.zeros(3, 1, 2))   # B = 1 is a batch
    assert est.batch_size == 1


def test_online_gaussian_pi_single_state_dict_round_trip_and_reset():
    """A single estimator's state_dict loaded into a fresh one (empty history of another shape) continues with
    the same numbers as the original (compared value by value); reset() forgets everything, after which a new
    batch size is accepted and the estimate equals that of a new estimator fed the same data."""
    from pitorch import OnlineGaussianPI
    g = torch.Generator().manual_seed(3)
    data = torch.randn(12, 6, 2, dtype=torch.float64, generator=g)
    est = OnlineGaussianPI(2, tau=2, decay=0.95)
    for t in range(10):
        est.update(data[t])
    fresh = OnlineGaussianPI(2, tau=2, decay=0.95)
    fresh.load_state_dict(est.state_dict())
    assert fresh.history.shape == (2, 6, 2)
    for t in (10, 11):
        est.update(data[t])
        fresh.update(data[t])
    torch.testing.assert_close(fresh.cov, est.cov, rtol=0, atol=0)
    est.reset()
    assert est.steps == 0 and est.batch_size is None and est.history.shape == (2, 0, 2)
    other = OnlineGaussianPI(2, tau=2, decay=0.95)
    for t in range(8):
        est.update(data[t, :3])
        other.update(data[t, :3])
    torch.testing.assert_close(est.cov, other.cov, rtol=0, atol=0)
    assert float(est.value()) == float(other.value())


@pytest.mark.parametrize("where", ["first", "last"])
def test_ksg_refuses_a_sensor_constant_in_only_one_of_the_two_windows(where):
    """ksg_pi with standardize=True must refuse a coordinate whose standard deviation is 0 in x = s_t or in
    y = s_{t+τ} alone (a series constant except at its last or first sample): dividing by that deviation is
    what the check exists to prevent (computed here: the std of the window is exactly 0)."""
    from pitorch import ksg_pi
    g = torch.Generator().manual_seed(0)
    s = torch.randn(40, 2, dtype=torch.float64, generator=g)
    s[:, 1] = 0.0
    s[-1 if where == "first" else 0, 1] = 1.0          # only y (resp. x) sees the one non-zero sample
    x, y = s[:-1].numpy(), s[1:].numpy()
    assert (x[:, 1].std() == 0) == (where == "first") and (y[:, 1].std() == 0) == (where == "last")
    with pytest.raises(ValueError) as info:
        ksg_pi(s, k=3)
    assert str(info.value) == ("samples have a constant sensor: its standard deviation is 0, so it cannot be "
                               "standardized (drop it, or pass standardize=False)")
