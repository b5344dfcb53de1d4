"""``python -m benchmarks.rl --from``: saved results of separate runs merge into one table and figure.

The runs themselves take minutes each and are not part of the tests; these results are written by hand in the
format ``benchmarks.rl`` saves, and the table is checked against NumPy's mean and standard deviation.
"""

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from benchmarks import rl  # noqa: E402


def _result(env, explore, seed, cov, curve):
    return {"env": env, "explore": explore, "seed": seed, "wall_s": 1.0,
            "coverage": {str(k): v for k, v in cov.items()},
            "eval_return": curve[max(curve)], "eval_curve": {str(k): v for k, v in curve.items()},
            "acting_fraction": 0.25}


def _save(path, results, at):
    path.write_text(json.dumps({"steps": max(at), "at": at, "results": results}))
    return str(path)


def test_saved_runs_merge_into_one_table_and_figure(tmp_path, capsys):
    none = [_result("HalfCheetah-v5", "none", s, {10: c, 20: 2 * c}, {10: -r, 20: r})
            for s, c, r in [(1, 3, 10.0), (2, 5, 30.0), (3, 10, 50.0)]]
    dep = [_result("HalfCheetah-v5", "dep", s, {10: c, 20: c + 1}, {10: r, 20: 2 * r})
           for s, c, r in [(1, 7, 1.0), (2, 9, 2.0)]]
    a = _save(tmp_path / "a.json", none, [10, 20])
    b = _save(tmp_path / "b.json", dep, [10, 20])
    assert rl.main(["--from", a, b, "--out", str(tmp_path / "merged")]) == 0
    md = (tmp_path / "merged" / "rl.md").read_text()
    assert (tmp_path / "merged" / "rl.png").stat().st_size > 0
    header, _, row_none, row_dep = md.strip().splitlines()[-4:]
    assert header == ("| body | exploration | coverage at 10 | coverage at 20 | eval return at 10 | eval return at 20 "
                      "| final eval return | seeds |")

    def cell(xs):
        return f"{np.mean(xs):.1f} ± {np.std(xs, ddof=1):.1f}"

    assert row_none == (f"| HalfCheetah-v5 | none | {cell([3, 5, 10])} | {cell([6, 10, 20])} | "
                        f"{cell([-10, -30, -50])} | {cell([10, 30, 50])} | {cell([10, 30, 50])} | 3 |")
    assert row_dep == (f"| HalfCheetah-v5 | dep | {cell([7, 9])} | {cell([8, 10])} | {cell([1, 2])} | "
                       f"{cell([2, 4])} | {cell([2, 4])} | 2 |")
    assert row_dep in capsys.readouterr().out
    merged = json.loads((tmp_path / "merged" / "rl.json").read_text())
    assert merged["at"] == [10, 20] and merged["steps"] == 20
    assert [(r["explore"], r["seed"]) for r in merged["results"]] == [("none", 1), ("none", 2), ("none", 3),
                                                                       ("dep", 1), ("dep", 2)]
    assert rl.main(["--from", str(tmp_path / "merged" / "rl.json"), "--out", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "rl.md").read_text().splitlines()[2:] == md.splitlines()[2:]


def test_a_missing_or_foreign_file_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        rl.main(["--from", str(tmp_path / "nothing.json"), "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "nothing.json" in capsys.readouterr().err
    foreign = tmp_path / "foreign.json"
    foreign.write_text('{"steps": 10}')
    with pytest.raises(SystemExit) as e:
        rl.main(["--from", str(foreign), "--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "foreign.json" in err and "is not an rl.json" in err
    assert not (tmp_path / "rl.md").exists()


@pytest.mark.parametrize("content,reason", [
    ('{"steps": 1, "at": [10], "results": []}', "it holds no result"),
    ('{"steps": 1, "at": [10], "results": [{"env": "x", "coverage": {}}]}', "KeyError: 'explore'"),
    ('{"steps": 1, "at": [10], "results": [3]}', "a result is not a run's"),
])
def test_a_file_without_runs_is_named(tmp_path, capsys, content, reason):
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    with pytest.raises(SystemExit) as e:
        rl.main(["--from", str(bad), "--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and reason in err


def test_the_same_run_twice_is_refused_not_counted_twice(tmp_path, capsys):
    """Two files holding one run (the same file given twice, a copy) would halve its spread and double its seeds."""
    a = _save(tmp_path / "a.json", [_result("Ant-v5", "dep", 1, {10: 4}, {10: 1.0})], [10])
    b = _save(tmp_path / "b.json", [_result("Ant-v5", "dep", 1, {10: 4}, {10: 1.0})], [10])
    with pytest.raises(SystemExit) as e:
        rl.main(["--from", a, b, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "repeats Ant-v5 dep 1 of" in capsys.readouterr().err


def test_the_evaluation_curve_is_read_back_at_the_steps_sb3_logged_it(tmp_path):
    """``eval_curve`` reads what SB3's logger writes for ``EvalCallback`` (its TensorBoard format), keyed by the
    step as a string; a run that never evaluated has no curve."""
    from stable_baselines3.common.logger import configure

    logger = configure(str(tmp_path / "run"), ["tensorboard"])
    for step, value in [(10, -1.5), (20, 2.25), (30, 7.0)]:
        logger.record("eval/mean_reward", value)
        logger.record("eval/mean_ep_length", step * 10.0)
        logger.record("rollout/ep_rew_mean", 100.0)
        logger.dump(step)
    logger.close()
    assert rl.eval_curve(tmp_path / "run") == {"10": -1.5, "20": 2.25, "30": 7.0}
    assert rl.eval_curve(tmp_path / "run", "eval/mean_ep_length") == {"10": 100.0, "20": 200.0, "30": 300.0}
    (tmp_path / "none").mkdir()
    assert rl.eval_curve(tmp_path / "none") == {}


def test_the_table_gives_the_final_evaluation_episode_length_where_the_runs_recorded_it():
    """A body whose return counts a bonus per healthy step (Ant, Hopper): the last evaluation's episode length
    (at the last step, not the last key written) beside the return, mean ± sd over the seeds; runs saved
    before it was recorded leave it out."""
    rs = [_result("Ant-v5", "dep", s, {10: 1}, {10: 0.0, 20: 1.0}) for s in (1, 2, 3)]
    for r, lengths in zip(rs, [{"20": 900.0, "10": 50.0}, {"10": 1.0, "20": 1000.0}, {"20": 500.0, "10": 2.0}],
                          strict=True):
        r["eval_length"] = lengths
    header, _, row = rl.table(rs, [10]).splitlines()
    assert header.endswith("| final eval return | final eval episode length | seeds |")
    x = np.array([900.0, 1000.0, 500.0])
    assert row.endswith(f"| {x.mean():.1f} ± {x.std(ddof=1):.1f} | 3 |")
    assert "episode length" not in rl.table([_result("Ant-v5", "dep", 1, {10: 1}, {10: 0.0})], [10])


@pytest.mark.parametrize("args, message", [
    (["--explore", "dep,foo"], "explore must be one of"),
    (["--at", "abc"], "--at must be steps separated by commas"),
    (["--steps", "100", "--at", "50,200"], "--at = '50,200' must be steps in [1, --steps = 100]"),
    (["--envs", "HalfCheetah-v5,Nope-v1"], "--envs: 'Nope-v1' cannot be made"),
    (["--seeds", "3:1"], "--seeds must look like"),
    (["--set", "probability=3"], "probability = 3.0 is out of range"),
])
def test_bad_input_exits_2_before_any_run(args, message, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rl, "measure", lambda *a, **k: pytest.fail("a run started"))
    with pytest.raises(SystemExit) as exit_:
        rl.main([*args, "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
