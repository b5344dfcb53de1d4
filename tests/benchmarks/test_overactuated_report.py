"""``python -m benchmarks.overactuated --from``: a population summary of the overactuated experiment becomes the
table and the figure of coverage against k. The runs take minutes and are not part of the tests; this summary is
written by hand in the format ``python -m train`` saves, and the table is checked against NumPy's statistics."""

import json

import numpy as np

from benchmarks import overactuated


def _summary(values):
    members = []
    for (k, seed), (dep, uniform) in values.items():
        members.append({"name": f"actuators_per_joint={k},seed={seed}",
                        "scalars": {"dep/world/effector_coverage": dep, "uniform/world/effector_coverage": uniform,
                                    "dep/world/joint_spread": dep / 1e4, "dep/controller/lr": 0.0}})
    return {"experiment": "overactuated", "members": members}


def test_a_saved_population_becomes_the_table_and_figure(tmp_path, capsys):
    values = {(1, 1): (1400.0, 800.0), (1, 2): (1500.0, 900.0), (100, 1): (1380.0, 60.0), (100, 2): (1450.0, 50.0)}
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(_summary(values)))
    assert overactuated.main(["--from", str(path), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "overactuated.md").read_text()
    assert (tmp_path / "out" / "overactuated.png").stat().st_size > 0
    coverage_table = md.split("joint spread")[0]
    rows = {line.split("|")[1].strip(): line for line in coverage_table.splitlines()
            if line.startswith("| ") and "k =" not in line}
    dep100 = [1380.0, 1450.0]
    want = f"{np.mean(dep100):.0f} ± {np.std(dep100, ddof=1):.0f} (1380, 1450)"
    assert want in rows["dep"].split("|")[3]
    assert "| uniform | 850 ± 71 (800, 900) | 55 ± 7 (60, 50) |" in md
    saved = json.loads((tmp_path / "out" / "overactuated.json").read_text())
    assert saved["world/effector_coverage"]["uniform"]["100"] == [60.0, 50.0]
    assert "joint spread" in md and "controller/lr" not in md


def test_a_summary_without_the_measures_exits_2(tmp_path, capsys):
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"members": [{"name": "actuators_per_joint=1,seed=1", "scalars": {"x/y": 1.0}}]}))
    assert overactuated.main(["--from", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "holds no world/effector_coverage" in capsys.readouterr().err
    assert overactuated.main(["--from", str(tmp_path / "missing.json")]) == 2
