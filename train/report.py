"""``python -m train.report RUN_DIR [--out FILE.png]``: a one-page figure of a finished run for reports.

For every variant of the run: the sampled PI of the sensor stream (``info/pi_estimate``) over the steps, and
the dominant oscillation frequency; beside them the sensors' phase portrait of world 0 of one variant (TiPI's
where there is one), from its checkpoint. Reads ``metrics.jsonl`` and ``checkpoint.pt``, so it works on any
run directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pitorch.train.checkpoint import checkpoint_path, load


def _rows(vdir: Path) -> list[dict]:
    return [json.loads(line) for line in (vdir / "metrics.jsonl").read_text().splitlines()]


def figure(run_dir: str | Path, phase_variant: str | None = None):
    from pitorch.train.plots import pyplot

    plt = pyplot()
    run_dir = Path(run_dir)
    vdirs = sorted(p for p in run_dir.iterdir() if (p / "metrics.jsonl").exists()) or [run_dir]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for vdir in vdirs:
        rows = _rows(vdir)
        name = vdir.name if vdir != run_dir else run_dir.name.split("__")[0]
        for ax, key in zip(axes[:2], ("info/pi_estimate", "sensors/dominant_frequency"), strict=True):
            pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float))]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.plot(x, y, label=name, lw=1)
    axes[0].set_ylabel("info/pi_estimate (nats)")
    axes[1].set_ylabel("dominant frequency (cycles/step)")
    for ax in axes[:2]:
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    names = [v.name for v in vdirs]
    pick = vdirs[names.index(phase_variant)] if phase_variant in names else \
        vdirs[names.index("tipi")] if "tipi" in names else vdirs[0]
    phase = load(checkpoint_path(pick))["phase"][:, 0].numpy()   # (T, P, n): the run is member 0
    axes[2].plot(phase[:, 0], phase[:, 1] if phase.shape[1] > 1 else range(len(phase)), lw=0.6)
    axes[2].set_title(f"{pick.name}: sensors 0 and 1 of world 0, last {len(phase)} steps", fontsize=8)
    axes[2].set_xlabel("s_0")
    axes[2].set_ylabel("s_1")
    fig.suptitle(run_dir.name, fontsize=9)
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.report", description=__doc__)
    p.add_argument("run_dir")
    p.add_argument("--out", default=None, help="PNG file (default RUN_DIR/report.png)")
    p.add_argument("--phase", default=None, help="variant whose phase portrait to draw (default tipi, else the first)")
    args = p.parse_args(argv)
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"python -m train.report: error: {args.run_dir!r} is not a run directory", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else run_dir / "report.png"
    figure(run_dir, args.phase).savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
