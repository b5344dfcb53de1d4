"""``python -m benchmarks.overactuated``: DEP-RL's overactuation study, the hand's coverage and the joints' spread
against the number k of actuators per joint (not part of the tests).

One population per k (``python -m train --experiment overactuated --grid actuators_per_joint=...``, every rule and
floor as variants, ``--seeds``); prints mean ± sd over the seeds and writes ``overactuated.json``,
``overactuated.md`` (the table, each seed's value) and ``overactuated.png`` (coverage and spread against k, log
axes) to ``--out``. A population's summary.json made before can be read instead of running (``--from``).

    python -m benchmarks.overactuated --seeds 1:3 --ks 1,3,10,30,100,300 --out docs
    python -m benchmarks.overactuated --from runs/overactuated__pop18__1766000000/summary.json --out docs
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

MEASURES = {"world/effector_coverage": "hand coverage (2 cm cells)", "world/joint_spread": "joint spread (sd / range)"}
ORDER = ("dep", "tipi", "sox", "uniform", "colored", "pink", "random")


def run_grid(seeds: list[int], ks: list[int], steps: int | None, sets: list[str]) -> dict:
    """The population summary of the overactuated experiment over ``ks`` and ``seeds``."""
    from pitorch.train.config import apply_overrides, parse_set
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.members import make_members
    from pitorch.train.runner import run_population

    exp = EXPERIMENTS["overactuated"]
    cfg = apply_overrides(exp.config(), ({"steps": steps} if steps else {}) | parse_set(sets))
    members = make_members(cfg, seeds=seeds, grid={"actuators_per_joint": [str(k) for k in ks]})
    with tempfile.TemporaryDirectory() as d:
        return run_population(exp, members, Path(d) / "pop", progress=True)


def collect(summary: dict) -> dict:
    """{measure: {variant: {k: [values over seeds]}}} from a population summary."""
    from pitorch.train.scalars import variant_scalars

    out: dict = {}
    for m in summary["members"]:
        k = int(dict(x.split("=") for x in m["name"].split(","))["actuators_per_joint"])
        for variant, scalars in variant_scalars(m["scalars"]).items():
            for measure, value in scalars.items():
                if measure in MEASURES:
                    out.setdefault(measure, {}).setdefault(variant, {}).setdefault(k, []).append(value)
    return out


def _cell(xs: list[float], digits: str) -> str:
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):{digits}} ± {sd:{digits}} ({', '.join(f'{x:{digits}}' for x in xs)})"


def table(data: dict) -> str:
    lines = []
    for measure, label in MEASURES.items():
        if measure not in data:
            continue
        ks = sorted({k for per in data[measure].values() for k in per})
        digits = ".0f" if "coverage" in measure else ".3f"
        lines += [f"**{label}** (mean ± sd over seeds, each seed in brackets)", "",
                  "| variant | " + " | ".join(f"k = {k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for v in (v for v in ORDER if v in data[measure]):
            lines.append(f"| {v} | " + " | ".join(_cell(data[measure][v][k], digits) if k in data[measure][v]
                                                  else "—" for k in ks) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {m: data[m] for m in MEASURES if m in data}          # coverage first
    fig, axes = plt.subplots(1, len(data), figsize=(6 * len(data), 4.2))
    axes = [axes] if len(data) == 1 else list(axes)
    for ax, (measure, per) in zip(axes, data.items(), strict=True):
        for v in (v for v in ORDER if v in per):
            ks = sorted(per[v])
            mean = [statistics.mean(per[v][k]) for k in ks]
            lo = [min(per[v][k]) for k in ks]
            hi = [max(per[v][k]) for k in ks]
            style = {"lw": 2.5} if v == "dep" else {"lw": 1.3, "ls": "--" if v in ("tipi", "sox") else "-"}
            line, = ax.plot(ks, mean, marker="o", label=v, **style)
            ax.fill_between(ks, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("k, actuators per joint (gear 1/k)")
        ax.set_ylabel(MEASURES[measure])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("The overactuated arm: mean and range over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.overactuated", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1:3")
    p.add_argument("--ks", default="1,3,10,30,100,300", help="the values of actuators_per_joint")
    p.add_argument("--steps", type=int, default=None, help="loop steps (default: the experiment's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a field of the experiment")
    p.add_argument("--from", dest="saved", default=None, metavar="SUMMARY_JSON",
                   help="a population summary.json of the experiment, read instead of running")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "out"))
    args = p.parse_args(argv)
    from pitorch.train.config import ConfigError
    from pitorch.train.members import parse_seeds

    try:
        if args.saved:
            summary = json.loads(Path(args.saved).read_text())
        else:
            ks = [int(k) for k in args.ks.split(",")]
            summary = run_grid(parse_seeds(args.seeds), ks, args.steps, args.set)
        data = collect(summary)
        if not data:
            raise ConfigError("the summary holds no world/effector_coverage or world/joint_spread of the "
                              "overactuated experiment")
    except (ConfigError, ValueError, OSError, KeyError) as e:
        print(f"python -m benchmarks.overactuated: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "overactuated.json").write_text(json.dumps({m: {v: {str(k): xs for k, xs in per.items()}
                                                           for v, per in d.items()} for m, d in data.items()},
                                                      indent=1))
    text = table(data)
    (out / "overactuated.md").write_text(text)
    figure(data, out / "overactuated.png")
    print(text)
    print(f"wrote {out / 'overactuated.png'}, {out / 'overactuated.md'}, {out / 'overactuated.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
