"""Smoke tests of ``python -m benchmarks``: the CLI starts, every section runs at toy sizes and returns finite
numbers under the expected keys, and the NumPy / SciPy references compute what pitorch computes.

No timing is asserted anywhere (the machines are shared and noisy); only structure, finiteness and agreement.
"""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import __main__ as bench
from benchmarks import linalg

ROOT = Path(__file__).resolve().parents[2]


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_help_exits_zero():
    out = subprocess.run([sys.executable, "-m", "benchmarks", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    for flag in ("--quick", "--out", "--sections", "--threads"):
        assert flag in out.stdout


def test_bad_section_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        bench.main(["--tiny", "--no-write", "--sections", "pi,nonsense"])
    assert exc.value.code == 2


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """One tiny benchmark run for the tests below, once per xdist worker (module-scoped, it was made again each
    time a worker came back to this module: three runs of 13 s in one ``make test``)."""
    out = tmp_path_factory.mktemp("bench")
    assert bench.main(["--tiny", "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_tiny_run_writes_results_figure_and_report(tiny):
    out, res = tiny
    assert (out / "growth.png").stat().st_size > 0
    assert "TARGETS" in (out / "report.txt").read_text()
    for key in ("machine", "plan", "threads", "sections", "targets", "wall_time_s", "errors"):
        assert key in res
    assert not res["errors"]
    assert res["machine"]["nproc"] >= 1 and res["machine"]["torch"]
    expected = {"pi", "stability", "kronecker", "loop", "loop_threads", "rule", "rule_agreement", "tanh",
                "growth_pi", "growth_loop", "cand_batch_last", "cand_2x2", "cand_tipi", "population"}
    assert expected <= set(res["sections"])
    assert {t["target"].split(",")[0] for t in res["targets"]} >= {
        "PI forward vs SciPy loop", "Loop env-steps/s / bare simulation", "Loop env-steps/s / NumPy loop"}


def test_tiny_pi_section(tiny):
    S = tiny[1]["sections"]
    for row in S["pi"]["rows"]:
        for key in ("scipy_fwd", "scipy_fwd_bwd", "torch_fwd", "torch_fwd_bwd", "speedup_fwd", "bwd_over_fwd"):
            assert _finite(row[key]) and (key == "bwd_over_fwd" or row[key] > 0), (key, row[key])
        assert row["max_abs_error_pi"] < 1e-8 and row["max_rel_error_grad"] < 1e-8
    for row in S["stability"]["rows"]:
        assert all(_finite(row[k]) for k in ("lyapunov", "lyapunov_nocheck", "spectral_radius", "eig_over_solve"))
    for row in S["kronecker"]["rows"]:
        assert all(_finite(row[k]) for k in ("doubling_fwd", "kronecker_fwd", "doubling_fwd_bwd", "kronecker_fwd_bwd"))


def test_tiny_loop_section(tiny):
    S = tiny[1]["sections"]
    for row in S["loop"]["rows"]:
        assert not row["errors"], row["errors"]
        assert set(row["env_steps_per_s"]) == {"loop", "pieces", "pieces_unchecked", "numpy", "bare"}
        assert all(_finite(v) and v > 0 for v in row["env_steps_per_s"].values())
        assert _finite(row["loop_over_bare"]) and _finite(row["loop_over_numpy"])
    for row in S["rule"]["rows"]:
        assert all(_finite(row[k]) for k in ("torch_rule", "objective_fwd_bwd", "numpy_rule", "torch_over_numpy"))
    assert S["rule_agreement"]["max_abs_diff"] < 1e-10


def test_tiny_tanh_growth_candidates(tiny):
    S = tiny[1]["sections"]
    rows = S["tanh"]["rows"]
    assert rows and rows[0]["world"] == "ChainWorld"
    for row in rows:
        assert row["finite"] and _finite(row["overhead"])
        assert set(row["breakdown"]) == {"controller", "tipi", "world", "model"}
    sw = S["tanh"]["swimmer"]
    if importlib.util.find_spec("mujoco") is not None:   # installed: a failing Swimmer benchmark is a failure
        assert sw["ran"], sw["skipped_because"]
        assert any(row["world"].startswith("Swimmer") for row in rows)
    else:
        assert not sw["ran"] and "mujoco" in sw["skipped_because"]
    for n, row in S["growth_pi"]["sec_per_call"].items():
        assert row and all(_finite(t) and t > 0 for t in row.values()), n
    for n, row in S["growth_loop"]["sec_per_step"].items():
        assert all(_finite(v["loop"]) and _finite(v["bare"]) for v in row.values()), n
    for row in S["cand_batch_last"]["rows"]:
        assert row["max_abs_diff_pi"] < 1e-10 and _finite(row["gain_fwd"])
    assert S["cand_2x2"]["rows"] and all(r["max_abs_diff_pi"] < 1e-8 for r in S["cand_2x2"]["rows"])
    assert all(r["max_abs_diff"] < 1e-10 for r in S["cand_tipi"]["rows"])


def test_numpy_rule_step_equals_torch_rule_step():
    """The NumPy reference loop takes the same controller step as the loop's gradient rule with PullbackGradient."""
    from benchmarks import rule_timing

    res = rule_timing.rule_agreement(n=3, B=16)
    assert res["max_abs_step"] > 0
    assert res["max_abs_diff"] < 1e-10 * max(1.0, res["max_abs_step"])


def test_scipy_baseline_matches_pitorch():
    import torch

    import pitorch

    R, D = linalg.random_problems(3, 5, seed=1)
    pi, grad = linalg.scipy_pi_and_grad(R.numpy(), D.numpy())
    Rg = R.clone().requires_grad_(True)
    ref = pitorch.predictive_information(Rg, D)
    ref.sum().backward()
    assert torch.allclose(torch.from_numpy(pi), ref.detach(), atol=1e-10)
    assert torch.allclose(torch.from_numpy(grad), Rg.grad, atol=1e-9)
    assert torch.allclose(torch.from_numpy(linalg.scipy_pi(R.numpy(), D.numpy())), ref.detach(), atol=1e-10)
