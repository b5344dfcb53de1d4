"""Refactoring changes no number: every linear experiment and tanh-chain, default config and seed at a small
budget, gives exactly the summary scalars recorded in ``tests/train/data/expected_summaries.json``.

The table was recorded from main before the layout work of issue 15 (and agreed, for every scalar the two have in
common, with the main of the session before, which had no ``controller/lr`` curve). Re-record it only for a change
that is meant to change the numbers, and say so in the commit: ``python tests/train/test_expected_values.py --record``.
"""

import json
import math
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data" / "expected_summaries.json"
EXPECTED = json.loads(DATA.read_text())


def _summary(name: str, steps: int, run_dir) -> dict:
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.runner import run_experiment

    exp = EXPERIMENTS[name]
    cfg = apply_overrides(exp.config(), {"steps": steps})
    summary = run_experiment(exp, cfg, run_dir, progress=False)
    return {k: v for k, v in summary["scalars"].items() if isinstance(v, (int, float))}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_summary_scalars_are_unchanged(name, tmp_path):
    want = EXPECTED[name]
    got = _summary(name, want["steps"], tmp_path)
    assert sorted(got) == sorted(want["scalars"]), "the set of summary scalars changed"
    changed = {k: (want["scalars"][k], v) for k, v in got.items()
               if not (v == want["scalars"][k] or (math.isnan(v) and math.isnan(want["scalars"][k])))}
    assert not changed, f"{len(changed)} scalars of {name} changed (recorded, now): {changed}"


if __name__ == "__main__" and "--record" in sys.argv:
    import tempfile

    import torch

    torch.set_num_threads(1)
    table = {}
    for name, steps in [("sweep", 300), ("resonance", 300), ("consistency", 300), ("hebbian", 300),
                        ("stationary", 300), ("landscape", 1), ("tanh-chain", 300)]:
        with tempfile.TemporaryDirectory() as d:
            table[name] = {"steps": steps, "scalars": _summary(name, steps, d)}
    DATA.write_text(json.dumps(table, indent=1, sort_keys=True))
    print(f"recorded {DATA}")
