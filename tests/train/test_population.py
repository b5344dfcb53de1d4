"""Populations (``--population``, ``--seeds``, ``--grid``): member k of a batched population gives the numbers of
the single run with its seed and config; the optimizers' stacked (leading P) steps equal their single steps;
per-member guard decisions; aggregation of the claims; resume after SIGKILL; the CLI's errors."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_train as conftest_run_train

from pitorch.train.config import ConfigError, apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.members import groups, make_members, parse_grid, parse_seeds
from pitorch.train.runner import run_experiment, run_population
from pitorch.train.stacking import stack_modules

TOL = 1e-6


def _compare(exp_name: str, tmp_path: Path, overrides: dict, *, seeds=(1, 2, 3), grid=None):
    """Run a population and each member's single run; every summary scalar must agree to TOL (relative to
    values above 1, absolute below); returns the largest such error."""
    exp = EXPERIMENTS[exp_name]
    cfg = apply_overrides(exp.config(), overrides)
    members = make_members(cfg, seeds=list(seeds), grid=grid)
    pop = run_population(exp, members, tmp_path / "pop", progress=False)
    assert pop["status"] == "done" and pop["population"] == len(members)
    worst = 0.0
    for m, row in zip(members, pop["members"], strict=True):
        single = run_experiment(exp, m.cfg, tmp_path / f"single-{m.name}", progress=False)["scalars"]
        got = row["scalars"]
        assert sorted(got) == sorted(single), (m.name, set(got) ^ set(single))
        for k, want in single.items():
            if isinstance(want, float) and math.isfinite(want):
                err = abs(got[k] - want) / max(1.0, abs(want))   # relative to values above 1
                worst = max(worst, err)
                assert err <= TOL, (m.name, k, got[k], want)
            else:
                assert str(got[k]) == str(want), (m.name, k)
    return pop, members, worst


@pytest.mark.parametrize("name, overrides, grid", [
    ("sweep", {"steps": 300}, {"lr": ["0.5", "1"]}),
    ("resonance", {"steps": 300, "variants": "phi"}, {"omega": ["0.8", "1.2"]}),
    ("consistency", {"steps": 300}, {"lr": ["0.01", "0.03"]}),
    ("stationary", {"steps": 300}, {"damping": ["0.05", "0.1"], "lr": ["0.02", "2.0"]}),
    ("hebbian", {"steps": 300, "batch": 64}, {"damping": ["0.3", "0.5"]}),
    ("tanh-chain", {"steps": 100}, {"inertia": ["0.4", "0.5"], "lr": ["0.1", "0.3"]}),
])
@pytest.mark.slow
def test_member_equals_its_single_run(name, overrides, grid, tmp_path):
    """Every logged scalar of every member equals its single run's to 1e-6 (float64, CPU); the grids vary
    learning rates, dampings and world parameters within one batched program (two seeds; one for the tanh
    chain's four grid points, whose single runs dominate the test's time)."""
    seeds = (1,) if name == "tanh-chain" else (1, 2)
    pop, members, worst = _compare(name, tmp_path, overrides, grid=grid, seeds=seeds)
    assert pop["batches"] == 1
    assert worst <= TOL


@pytest.mark.parametrize("rule", ["tipi", "sox", "dep"])
def test_the_stacked_rule_keeps_every_setting_of_the_members_rule(rule, tmp_path):
    """A run (a population of one) steps with one optimizer built from its members' rule records; it must carry
    every setting of theirs, none dropped to its default (as TiPI's recompute_g once was): in its parameter group,
    or as an attribute (check_finite, DEP's inverse model)."""
    from pitorch.train.loop import Loop

    exp = EXPERIMENTS["swimmer"]
    cfg = apply_overrides(exp.config(), {"steps": 4, "variants": rule, "tipi_recompute_g": False,
                                         "metric": False, "tau": 3, "sox_log_error": True, "dep_time_dist": 3,
                                         "dep_tau": 5})
    ((_, options),) = exp.variants(cfg)
    setup = exp.build(cfg, options, torch.Generator().manual_seed(1))
    own = setup.rule.settings
    assert own, "the record carries no settings: the test checks nothing"
    loop = Loop(setup, tmp_path, cfg, progress=False)
    opt = loop.setup.rule.optimizer
    group = opt.param_groups[0]
    for k, v in own.items():
        got = group[k] if k in group else getattr(opt, k)
        assert torch.equal(got, v) if isinstance(v, torch.Tensor) else got == v, k


def test_resonance_learning_c_agrees_until_the_guard_decides_at_every_step(tmp_path):
    """With c learned the resonance loop presses against the guard's spectral radius limit, and halving a step
    or not is a discrete decision: the members agree with their single runs to 1e-6 over the first 100 steps,
    before the guard acts at every step (docs/populations.md: what a population changes)."""
    _, _, worst = _compare("resonance", tmp_path, {"steps": 100, "variants": "phi+c"})
    assert worst <= TOL


@pytest.mark.slow
def test_sweep_default_budget_members_equal_single_runs(tmp_path):
    """At the default budget (the rounding differences have the whole run to grow), two seeds; and the sweep's
    claim at its default budget, for each member and its single run: φ → π/2 within 0.1 rad, every claim holds."""
    pop, _, worst = _compare("sweep", tmp_path, {"variants": "phi"}, seeds=(1, 2))
    assert worst <= TOL
    for row in pop["members"]:
        assert abs(row["scalars"]["phi/controller/angle"] - math.pi / 2) < 0.1
    single = json.loads(next((tmp_path).glob("single-*/summary.json")).read_text())
    assert abs(single["variants"]["phi"]["controller/angle"] - math.pi / 2) < 0.1
    assert all(c["holds"] for c in single["claims"]) and single["claims"]


def test_structural_fields_split_into_batches(tmp_path):
    """A grid over a field that changes the program (the batch size) runs as two batched programs, each member
    still equal to its single run."""
    pop, members, _ = _compare("stationary", tmp_path, {"steps": 200}, seeds=(1, 2), grid={"batch": ["8", "16"]})
    assert pop["batches"] == 2 and len(members) == 4
    assert groups(members) == [[0, 1], [2, 3]]


def test_guard_decides_member_by_member(tmp_path):
    """A learning rate 100 times too large makes the guard shrink or reject that member's steps only."""
    pop, members, _ = _compare("stationary", tmp_path, {"steps": 200}, seeds=(1,), grid={"lr": ["0.02", "2.0"]})
    by = {m.name: row["scalars"] for m, row in zip(members, pop["members"], strict=True)}
    small, large = by["lr=0.02,seed=1"], by["lr=2,seed=1"]
    assert all(k.startswith("stationary/") for k in (*small, *large))
    assert small.get("stationary/guard/shrunk", 0) + small.get("stationary/guard/rejected", 0) == 0
    assert large.get("stationary/guard/shrunk", 0) + large.get("stationary/guard/rejected", 0) > 0


def test_summary_aggregates_claims(tmp_path):
    exp = EXPERIMENTS["sweep"]
    cfg = apply_overrides(exp.config(), {"steps": 300, "variants": "phi"})
    members = make_members(cfg, seeds=[1, 2, 3, 4])
    summary = run_population(exp, members, tmp_path / "pop", progress=False)
    on_disk = json.loads((tmp_path / "pop" / "summary.json").read_text())
    assert on_disk["population"] == 4 and len(on_disk["members"]) == 4
    (row,) = on_disk["claims"]
    phis = [m["scalars"]["phi/controller/angle"] for m in summary["members"]]
    dev = [abs(p - math.pi / 2) for p in phis]
    mean = sum(dev) / 4
    std = math.sqrt(sum((d - mean) ** 2 for d in dev) / 3)
    assert row["quantity"] == "|phi - pi/2|"
    assert row["value"]["mean"] == pytest.approx(mean, abs=1e-12)
    assert row["value"]["std"] == pytest.approx(std, abs=1e-12)
    assert row["value"]["min"] == pytest.approx(min(dev)) and row["value"]["max"] == pytest.approx(max(dev))
    assert row["holds"] == sum(d < 0.1 for d in dev) and row["members"] == 4
    # every scalar over the members, for tables over seeds (numpy's mean and sample standard deviation)
    agg = on_disk["over_members"]["phi/controller/angle"]
    assert agg["n"] == 4 and agg["mean"] == pytest.approx(float(np.mean(phis)), abs=1e-12)
    assert agg["std"] == pytest.approx(float(np.std(phis, ddof=1)), abs=1e-12)
    assert set(on_disk["over_members"]) == set(summary["members"][0]["scalars"])
    for m in members:   # each member's own directory: events, its summary and config
        d = tmp_path / "pop" / m.name
        assert (d / "metrics.jsonl").exists() and list(d.glob("events.out.tfevents.*"))
        assert json.loads((d / "summary.json").read_text())["member"] == m.name
        assert json.loads((d / "config.json").read_text())["seed"] == m.cfg.seed


def test_stack_modules_refuses_structural_differences():
    from pitorch.models import LinearForwardModel

    with pytest.raises(ValueError, match="forgetting"):
        stack_modules([LinearForwardModel(2, 2, forgetting=0.99), LinearForwardModel(2, 2, forgetting=0.9)])


# ---- the member list and the CLI ----------------------------------------------------------------------------


def test_parse_seeds_and_grid():
    assert parse_seeds("1:4") == [1, 2, 3, 4]
    assert parse_seeds("1:2,7") == [1, 2, 7]
    assert parse_grid(["lr=0.5,1", "damping=0.1"]) == {"lr": ["0.5", "1"], "damping": ["0.1"]}
    for bad in ("4:1", "a", "1,1", ""):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)
    with pytest.raises(ConfigError, match="--grid"):
        parse_grid(["lr"])
    cfg = EXPERIMENTS["sweep"].config()
    with pytest.raises(ConfigError, match="lr"):
        make_members(cfg, grid={"lr": ["-1"]})
    with pytest.raises(ConfigError, match="unknown config key 'nope'"):
        make_members(cfg, grid={"nope": ["1"]})
    assert [m.cfg.seed for m in make_members(apply_overrides(cfg, {"seed": 5}), population=3)] == [5, 6, 7]


def run_train(*args, env_extra=None):
    """``python -m train`` as a process; the tests read its exit status themselves."""
    return conftest_run_train(*args, check=False, env_extra=env_extra)


@pytest.mark.parametrize("args, message", [
    (["--population", "0"], "--population must be an integer >= 1"),
    (["--seeds", "3:1"], "--seeds must look like"),
    (["--grid", "lr=-1"], "lr = -1.0 is out of range"),
    (["--experiment", "landscape", "--population", "2"], "training loop"),
    (["--population", "2", "--seeds", "1:3"], "does not match"),
])
def test_cli_errors(args, message, tmp_path):
    out = run_train(*args, "--logdir", str(tmp_path), "--no-progress")
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_population_sigkill_resume_is_bit_identical(tmp_path):
    """SIGKILL at loop step 130 of a population (after its checkpoint at step 100 and events past it), then
    --resume: every member's metrics.jsonl equals that of an uninterrupted population run, line for line."""
    args = ["--experiment", "tanh-chain", "--seeds", "1:3", "--steps", "200", "--no-progress",
            "--set", "checkpoint_every=100", "--set", "variants=tipi,random"]
    full = run_train(*args, "--logdir", str(tmp_path / "full"))
    assert full.returncode == 0, full.stderr
    killed = run_train(*args, "--logdir", str(tmp_path / "killed"), env_extra={"PITORCH_FAULT": "SIGKILL@130"})
    assert killed.returncode == -9
    (run_dir,) = (tmp_path / "killed").iterdir()
    resumed = run_train("--resume", str(run_dir), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert "over 3 seeds" in resumed.stdout
    (full_dir,) = (tmp_path / "full").iterdir()
    for seed in (1, 2, 3):
        for variant in ("tipi", "random"):
            a = (full_dir / f"seed={seed}" / variant / "metrics.jsonl").read_text()
            b = (run_dir / f"seed={seed}" / variant / "metrics.jsonl").read_text()
            assert a == b, (seed, variant)
    s_full = json.loads((full_dir / "summary.json").read_text())
    s_res = json.loads((run_dir / "summary.json").read_text())
    assert s_full["members"] == s_res["members"]


def test_member_spectra_equal_the_single_spectrum_before_and_after_the_ring_wraps():
    """dominant_frequencies reads the ring in place (window shifted instead of the samples): it must give the
    spectral peak of each member's time-ordered window (NumPy: Hann window, mean removed, |rfft|² summed over
    worlds and sensors), before and after the buffer wraps."""
    import numpy as np

    from pitorch.train.diagnostics import SPECTRUM_STEPS, Ring, dominant_frequencies

    def peak(x):   # x (T, B, n), time-ordered
        x = x.numpy().astype(np.float32)
        x = (x - x.mean(0)) * np.hanning(x.shape[0])[:, None, None]
        power = (np.abs(np.fft.rfft(x, axis=0)) ** 2).sum((1, 2))
        return (int(power[1:].argmax()) + 1) / x.shape[0]

    g = torch.Generator().manual_seed(0)
    ring = Ring(SPECTRUM_STEPS, (5, 3, 2), torch.float64, "cpu")
    freqs = 0.07 * torch.arange(1, 6, dtype=torch.float64)
    seen = 0
    for t in range(700):
        x = torch.sin(2 * math.pi * freqs * t)[:, None, None] + 0.3 * torch.randn(5, 3, 2, generator=g,
                                                                                   dtype=torch.float64)
        ring.push(x)
        if t + 1 in (100, 150, 256, 257, 400, 700):
            got = dominant_frequencies(ring.buf, ring.count)
            if t + 1 < SPECTRUM_STEPS // 2:
                assert got is None
                continue
            want = [peak(ring.value()[:, k]) for k in range(5)]
            assert got.tolist() == pytest.approx(want, rel=1e-6)
            seen += 1
    assert seen == 5


def test_body_members_equal_their_single_runs(tmp_path):
    """A population of swimmers (each member with its own bodies, seed and sensor noise; TiPI, DEP and the
    random baseline batched): every scalar equals its single run's to 1e-6. The body's actions pass through
    float32, so here the runs agree to about 1e-8."""
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium")
    pop, _, worst = _compare("swimmer", tmp_path, {"steps": 150, "variants": "tipi,dep,random", "clip_steps": 0,
                                                   "log_every": 10}, seeds=(1, 2))
    assert pop["batches"] == 1
    assert worst <= TOL


def test_a_diverging_member_ends_alone(tmp_path):
    """Members whose sensors pass max_abs_sensor end as failed, with the error; the others start their batch
    again without them and end with their single runs' numbers; summary.json counts done and failed."""
    exp = EXPERIMENTS["stationary"]
    cfg = apply_overrides(exp.config(), {"steps": 150, "max_abs_sensor": 100.0})
    members = make_members(cfg, seeds=[1, 2], grid={"sigma2": ["1", "1e6"]})
    summary = run_population(exp, members, tmp_path / "pop", progress=False)
    assert summary["members_done"] == 2 and set(summary["members_failed"]) == {"sigma2=1e+06,seed=1",
                                                                               "sigma2=1e+06,seed=2"}
    assert all("diverging" in why for why in summary["members_failed"].values())
    assert summary["claims"][0]["members"] == 2
    for m, row in zip(members, summary["members"], strict=True):
        own = json.loads((tmp_path / "pop" / m.name / "summary.json").read_text())
        if m.cfg.sigma2 > 1:
            assert row["status"] == own["status"] == "failed"
            continue
        single = run_experiment(exp, m.cfg, tmp_path / m.name, progress=False)["scalars"]
        assert row["status"] == "done"
        for k, v in single.items():
            assert abs(row["scalars"][k] - v) <= TOL * max(1.0, abs(v)), (m.name, k)
    assert json.loads((tmp_path / "pop" / "population.json").read_text())["failed"].keys() == \
        summary["members_failed"].keys()


@pytest.mark.parametrize("sizes", [(128, 128), (96,) * 7, (16, 32, 4096, 48)])
def test_member_noise_is_each_single_runs_noise(sizes):
    """Draws of multiples of 16 values from MemberNoise (drawn ahead in blocks) equal each member's separate
    draws from its own generator, value for value, across block boundaries and after a state_dict round trip."""
    from pitorch.models.tensors import MemberNoise, draw_normal

    P = 3
    single = [torch.Generator().manual_seed(10 + k) for k in range(P)]
    noise = MemberNoise([torch.Generator().manual_seed(10 + k) for k in range(P)])
    noise.BLOCK = 160   # small blocks: many refills
    for rep in range(3):
        for n in sizes:
            got = draw_normal((P, n // 16, 16), torch.float64, torch.device("cpu"), noise)
            want = torch.stack([torch.randn(n // 16, 16, dtype=torch.float64, generator=g) for g in single])
            assert torch.equal(got, want), (rep, n)
        if rep == 1:   # a checkpoint: the generators' states and the values drawn ahead
            states, ahead = [g.get_state() for g in noise], noise.state_dict()
            noise = MemberNoise([torch.Generator() for _ in range(P)])
            noise.BLOCK = 160
            for g, st in zip(noise, states, strict=True):
                g.set_state(st)
            noise.load_state_dict(ahead)
    with pytest.raises(ValueError, match="multiple of 16"):
        noise.take(8)
