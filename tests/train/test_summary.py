"""summary.json has one key scheme, whatever the number of variants: ``variants[variant][tag]``, and ``scalars``
with the keys ``"{variant}/{tag}"``; an experiment without variants has one, named after the experiment."""

import json

from pitorch.train.config import apply_overrides
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.members import make_members
from pitorch.train.runner import run_experiment, run_population


def _run(name, tmp_path, **overrides):
    exp = EXPERIMENTS[name]
    cfg = apply_overrides(exp.config(), {"steps": 40, **overrides})
    return run_experiment(exp, cfg, tmp_path / f"{name}-{len(list(tmp_path.iterdir()))}", progress=False)


def _scheme(summary):
    assert summary["scalars"] == {f"{v}/{k}": x for v, r in summary["variants"].items() for k, x in r.items()}
    return summary


def test_one_variant_or_two_give_the_same_keys(tmp_path):
    one = _scheme(_run("sweep", tmp_path, variants="phi"))
    two = _scheme(_run("sweep", tmp_path))
    assert set(one["variants"]) == {"phi"} and set(two["variants"]) == {"phi", "phi+c"}
    assert set(one["scalars"]) < set(two["scalars"]) and "phi/controller/angle" in one["scalars"]
    assert one["scalars"]["phi/controller/angle"] == two["scalars"]["phi/controller/angle"]


def test_an_experiment_without_variants_names_its_one_after_itself(tmp_path):
    summary = _scheme(_run("stationary", tmp_path))
    assert set(summary["variants"]) == {"stationary"}
    assert "stationary/info/pi_true" in summary["scalars"]


def test_population_members_use_the_same_scheme(tmp_path):
    exp = EXPERIMENTS["sweep"]
    cfg = apply_overrides(exp.config(), {"steps": 40, "variants": "phi"})
    pop = run_population(exp, make_members(cfg, seeds=[1, 2]), tmp_path / "pop", progress=False)
    for m in pop["members"]:
        own = _scheme(json.loads((tmp_path / "pop" / m["name"] / "summary.json").read_text()))
        assert m["scalars"] == own["scalars"] and set(own["variants"]) == {"phi"}
    assert "phi/controller/angle" in pop["over_members"]
