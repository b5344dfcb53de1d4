"""models.random_actions.RandomActions, the floors' controller: the uniform and the coloured process against their
closed forms (variance, autocorrelation, range), the pink process against pink-noise-rl's own series and a 1/f
spectrum, seeded draws, members as their single runs, errors."""

import numpy as np
import pytest
import torch

from pitorch.models.random_actions import RandomActions

F64 = torch.float64


def _actions(process, steps=20000, batch=4, rate=0.1, seed=0):
    ctrl = RandomActions(3, 2, batch, process=process, rate=rate, generator=torch.Generator().manual_seed(seed))
    s = torch.zeros(batch, 3, dtype=F64)
    return torch.stack([ctrl(s) for _ in range(steps)]).numpy()      # (steps, B, m)


def test_uniform_actions_are_iid_uniform_on_the_range():
    a = _actions("uniform")
    assert a.min() >= -1 and a.max() <= 1
    assert a.mean() == pytest.approx(0.0, abs=0.01)
    assert a.var() == pytest.approx(1 / 3, rel=0.02)
    lag1 = np.mean(a[1:] * a[:-1]) / a.var()
    assert abs(lag1) < 0.02


def test_colored_actions_follow_the_colored_process_scaled_and_clipped():
    """The state n <- n + sqrt(r) U(-1, 1) - r n has Var n = 1 / (3 (2 - r)) and lag-k correlation (1 - r)^k; the
    actions are clip(sqrt(2 - r) n, -1, 1) at every step (variance 1/3 before the clip)."""
    r = 0.1
    ctrl = RandomActions(3, 2, 4, process="colored", rate=r, generator=torch.Generator().manual_seed(0))
    s = torch.zeros(4, 3, dtype=F64)
    a, n = [], []
    for _ in range(60000):
        a.append(ctrl(s).numpy())
        n.append(ctrl.color.numpy().copy())
    a, n = np.stack(a)[2000:], np.stack(n)[2000:]      # past the start from n = 0
    np.testing.assert_array_equal(a, np.clip(np.sqrt(2 - r) * n, -1, 1))
    assert n.var() == pytest.approx(1 / (3 * (2 - r)), rel=0.05)
    for k in (1, 5, 10):
        corr = np.mean(n[k:] * n[:-k]) / n.var()
        assert corr == pytest.approx((1 - r) ** k, abs=0.03), k


def test_white_colored_noise_is_uniform():
    """r = 1: n = U(-1, 1) at every step, scaled by sqrt(2 - 1) = 1: the colored process is the uniform one."""
    np.testing.assert_array_equal(_actions("colored", steps=50, rate=1.0), _actions("uniform", steps=50))


def test_pink_actions_are_pink_noise_rl_series_scaled_and_clipped():
    """Each block of PINK_STEPS actions is clip(x / sqrt(3)) of pink-noise-rl's powerlaw_psd_gaussian(1, (B, m, T))
    drawn with a NumPy generator seeded from the module's torch generator (its next 62-bit integer)."""
    from pink.colorednoise import powerlaw_psd_gaussian

    from pitorch.models.random_actions import PINK_STEPS

    gen, twin = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    ctrl = RandomActions(3, 2, 4, process="pink", generator=gen)
    s = torch.zeros(4, 3, dtype=F64)
    a = torch.stack([ctrl(s) for _ in range(2 * PINK_STEPS)]).numpy()    # (2T, B, m): two series
    for block in range(2):
        seed = int(torch.randint(0, 2**62, (1,), generator=twin))
        x = powerlaw_psd_gaussian(1.0, (4, 2, PINK_STEPS), rng=np.random.default_rng(seed))
        np.testing.assert_array_equal(a[block * PINK_STEPS:(block + 1) * PINK_STEPS],
                                      np.clip(x / np.sqrt(3), -1, 1).transpose(2, 0, 1))


def test_pink_actions_have_a_one_over_f_spectrum():
    """Averaged over 40 series, the power spectral density falls as f^-1: a fitted log-log slope near -1 (white
    noise: 0; the coloured process is flat below its corner and falls as f^-2 above it)."""
    from pitorch.models.random_actions import PINK_STEPS

    ctrl = RandomActions(1, 4, 10, process="pink", generator=torch.Generator().manual_seed(0))
    a = torch.stack([ctrl(torch.zeros(10, 1, dtype=F64)) for _ in range(PINK_STEPS)]).numpy()   # one series each
    power = (np.abs(np.fft.rfft(a.reshape(PINK_STEPS, -1), axis=0)) ** 2).mean(1)[1:]
    f = np.fft.rfftfreq(PINK_STEPS)[1:]
    slope = np.polyfit(np.log(f), np.log(power), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.15)
    assert a.var() == pytest.approx(1 / 3, rel=0.25) and np.abs(a).max() <= 1


def test_pink_members_draw_as_their_single_runs_and_resume():
    from pitorch.train.stacking import stack_modules

    gens = [torch.Generator().manual_seed(k) for k in (5, 6)]
    stacked = stack_modules([RandomActions(3, 2, 4, process="pink", generator=g) for g in gens])
    singles = [RandomActions(3, 2, 4, process="pink", generator=torch.Generator().manual_seed(k)) for k in (5, 6)]
    s = torch.zeros(2, 4, 3, dtype=F64)
    for _ in range(5):
        a = stacked(s)
        for k, one in enumerate(singles):
            torch.testing.assert_close(a[k], one(s[k]), rtol=0, atol=0)
    resumed = RandomActions(3, 2, 4, process="pink", generator=torch.Generator().manual_seed(99))
    resumed.load_state_dict(singles[0].state_dict())     # the series and the step within it travel in buffers
    torch.testing.assert_close(resumed(s[0]), singles[0](s[0]), rtol=0, atol=0)


def test_seeded_draws_reproduce_and_members_draw_as_their_single_runs():
    from pitorch.train.stacking import stack_modules

    np.testing.assert_array_equal(_actions("colored", steps=30, seed=3), _actions("colored", steps=30, seed=3))
    gens = [torch.Generator().manual_seed(k) for k in (5, 6)]
    stacked = stack_modules([RandomActions(3, 2, 4, process="colored", generator=g) for g in gens])
    singles = [RandomActions(3, 2, 4, process="colored", generator=torch.Generator().manual_seed(k)) for k in (5, 6)]
    s = torch.zeros(2, 4, 3, dtype=F64)
    for _ in range(10):
        a = stacked(s)
        for k, one in enumerate(singles):
            torch.testing.assert_close(a[k], one(s[k]), rtol=0, atol=0)
    assert stacked.C.shape == (2, 2, 3) and not stacked.C.any()   # the actions ignore the sensors


@pytest.mark.parametrize("kwargs,message", [
    ({"process": "brown"}, "process must be one of"),
    ({"rate": 0.0}, "rate must be"),
    ({"batch": 0}, "batch must be an integer >= 1"),
    ({"generator": 3}, "generator must be a torch.Generator"),
])
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RandomActions(3, 2, **kwargs)


def test_a_batch_of_the_wrong_size_is_named():
    with pytest.raises(ValueError, match=r"s must have shape \(B = 4, 3\)"):
        RandomActions(3, 2, 4)(torch.zeros(2, 3, dtype=F64))
