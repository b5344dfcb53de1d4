"""``python -m benchmarks.rl``: what self-organized exploration buys an off-policy agent (not part of the tests).

For each body, exploration and seed, one ``python -m train.rl`` run (pitorch.train.rl.run): the coverage of the
replay buffer (distinct 1 m cells of the root's x, y visited by its states; x alone for a planar body; the 2 cm
cells of the effector for a body with a fixed base, e.g. MyoSuite's arm) after
each of ``--at`` steps, and the agent's evaluation return (its own deterministic policy, no intervention) every
``--eval-every`` steps (default: the greatest common divisor of ``--at``); ``wall_s`` is the whole run's, its
evaluations included. Prints mean ± standard deviation over the seeds and writes ``rl.json``, ``rl.md`` and
``rl.png`` (coverage and evaluation return against steps) to ``--out``.

    python -m benchmarks.rl --envs HalfCheetah-v5,Ant-v5 --seeds 1:3 --steps 10000 --at 2500,5000,10000

Runs of one body or exploration each (one process per core) merge afterwards, without running anything:

    python -m benchmarks.rl --from out_none/rl.json out_dep/rl.json --out merged
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pitorch.train.config import ConfigError, apply_overrides, parse_set
from pitorch.train.members import parse_seeds
from pitorch.train.rl import EXPLORE, RLConfig, run

DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def measure(env_id: str, explore: str, seed: int, steps: int, at: list[int], overrides: dict,
            eval_every: int | None = None) -> dict:
    cfg = apply_overrides(RLConfig(), {"env_id": env_id, "explore": explore, "seed": seed, "steps": steps,
                                       "eval_every": eval_every or math.gcd(*at), "log_every": max(steps // 10, 1),
                                       **overrides})
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        summary, model = run(cfg, Path(d), progress=False)
        wall = time.perf_counter() - t0
        returns, lengths = eval_curve(Path(d)), eval_curve(Path(d), "eval/mean_ep_length")
    ex = model.exploration
    path = ex.path.array()
    return {"env": env_id, "explore": explore, "seed": seed, "steps": steps, "wall_s": wall,
            # keyed by the step count as a string, as the results read back from rl.json are
            "coverage": {str(k): ex.coverage_until(k) for k in at if k <= len(path)},
            "coverage_unit": "2 cm cells of the effector" if ex._site is not None else "1 m cells",
            "eval_return": summary["scalars"].get("eval/mean_reward"),
            "eval_curve": returns,
            # the evaluation episodes' length: where a body's return counts a bonus per healthy step, its share
            "eval_length": lengths,
            "acting_fraction": ex.acting_fraction()}


def eval_curve(run_dir: Path, tag: str = "eval/mean_reward") -> dict[str, float]:
    """The evaluation returns (or another of SB3's ``eval/`` scalars, ``tag``) that a run's TensorBoard events
    hold, keyed by the step as a string."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    if tag not in events.Tags()["scalars"]:
        return {}
    return {str(e.step): e.value for e in events.Scalars(tag)}


def _mean_sd(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "—"
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):.1f} ± {sd:.1f}"


def _last(curve: dict | None):
    """A curve's value at its last step (None for a run that has none)."""
    return curve[max(curve, key=int)] if curve else None


def table(results: list[dict], at: list[int]) -> str:
    """Mean ± sd over seeds per body and exploration: the coverage at each of ``at``, the evaluation return at
    each of ``at`` that the runs evaluated at (their ``eval_curve``), the final evaluation return and, where the
    runs recorded it, the final evaluation episode length (``eval_length``)."""
    evaluated = [k for k in at if any(str(k) in r.get("eval_curve", {}) for r in results)]
    lengths = any(r.get("eval_length") for r in results)
    lines = ["| body | exploration | " + " | ".join(f"coverage at {k}" for k in at)
             + "".join(f" | eval return at {k}" for k in evaluated) + " | final eval return"
             + " | final eval episode length" * lengths + " | seeds |",
             "|---|---|" + "---|" * (len(at) + len(evaluated) + lengths) + "---|---|"]
    for env in dict.fromkeys(r["env"] for r in results):
        for explore in dict.fromkeys(r["explore"] for r in results):
            rs = [r for r in results if r["env"] == env and r["explore"] == explore]
            if not rs:
                continue
            cells = [_mean_sd([r["coverage"].get(str(k)) for r in rs]) for k in at]
            cells += [_mean_sd([r.get("eval_curve", {}).get(str(k)) for r in rs]) for k in evaluated]
            cells.append(_mean_sd([r["eval_return"] for r in rs]))
            if lengths:
                cells.append(_mean_sd([_last(r.get("eval_length")) for r in rs]))
            lines.append(f"| {env} | {explore} | " + " | ".join(cells) + f" | {len(rs)} |")
    return "\n".join(lines)


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r["env"] for r in results))
    # one colour and place in the legend per exploration, whichever a figure holds, so that figures compare
    seen = set(r["explore"] for r in results)
    explorations = [e for e in EXPLORE if e in seen] + sorted(seen - set(EXPLORE))
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = {e: cycle[i % len(cycle)] for i, e in enumerate(list(EXPLORE) + sorted(seen - set(EXPLORE)))}
    curves = any(r.get("eval_curve") for r in results)
    rows = [("coverage", "buffer coverage (1 m cells)")] + [("eval_curve", "evaluation return")] * curves
    fig, axes = plt.subplots(len(rows), len(envs), figsize=(5 * len(envs), 3.6 * len(rows)), squeeze=False)
    for row, (key, label) in zip(axes, rows, strict=True):
        for ax, env in zip(row, envs, strict=True):
            for explore in explorations:
                rs = [r for r in results if r["env"] == env and r["explore"] == explore]
                steps = sorted({int(k) for r in rs for k in r.get(key, {})})
                ks = [k for k in steps if all(str(k) in r.get(key, {}) for r in rs)]
                if not rs or not ks:
                    continue
                c = np.array([[r[key][str(k)] for k in ks] for r in rs])
                ax.plot(ks, c.mean(0), marker="o", label=explore, color=colours[explore])
                ax.fill_between(ks, c.min(0), c.max(0), alpha=0.2, color=colours[explore])
            if key == "coverage":   # the unit of the body's coverage (2 cm cells of a fixed base's effector)
                unit = next((r.get("coverage_unit") for r in results if r["env"] == env), None)
                label = f"buffer coverage ({unit or '1 m cells'})"
            ax.set(title=env, xlabel="environment steps", ylabel=label)
            ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")   # 10k, not 10000 running into 15000
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


RESULT_KEYS = ("env", "explore", "seed", "coverage", "eval_return")


def load(paths) -> tuple[list[dict], list[int]]:
    """The results and the coverage steps of one or more ``rl.json`` files; ValueError naming the file for one
    that is not ``benchmarks.rl``'s, holds no result, or repeats a run (body, exploration, seed) of another."""
    results, at, where = [], [], {}
    for p in paths:
        try:
            data = json.loads(Path(p).read_text())
            rs, steps = data["results"], sorted(set(at) | set(data["at"]))
            if not isinstance(rs, list) or not rs:
                raise ValueError("it holds no result")
            for r in rs:
                if not isinstance(r, dict) or not isinstance(r.get("coverage"), dict):
                    raise ValueError(f"a result is not a run's: {str(r)[:60]}")
                missing = [k for k in RESULT_KEYS if k not in r]
                if missing:
                    raise KeyError(missing[0])
                run = (r["env"], r["explore"], r["seed"])
                if run in where:
                    raise ValueError(f"it repeats {' '.join(map(str, run))} of {where[run]!r}")
                where[run] = str(p)
                r.setdefault("steps", data.get("steps"))   # files written before a result named its budget
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{str(p)!r} is not an rl.json of python -m benchmarks.rl"
                             f" ({type(e).__name__}: {e})") from e
        results += rs
        at = steps
    return results, at


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rl", description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", default="HalfCheetah-v5,Ant-v5")
    p.add_argument("--explore", default=",".join(EXPLORE))
    p.add_argument("--seeds", default="1:3")
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--at", default="2500,5000,10000", help="steps at which the buffer's coverage is reported")
    p.add_argument("--eval-every", type=int, default=None,
                   help="steps between evaluations of the agent's own policy (default: the gcd of --at)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a field of train.rl's config")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--from", dest="saved", nargs="+", metavar="RL_JSON", default=None,
                   help="run nothing: merge these saved rl.json files into one rl.json, table and figure")
    args = p.parse_args(argv)
    if args.saved:
        missing = [f for f in args.saved if not Path(f).is_file()]
        if missing:
            p.error(f"--from: no such file {missing[0]!r}")
        try:
            results, at = load(args.saved)
        except (ValueError, KeyError, TypeError) as e:
            p.error(f"--from: {e}")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        steps = max((r["steps"] for r in results if r["steps"] is not None), default=None)
        (out / "rl.json").write_text(json.dumps({"steps": steps, "at": at, "results": results}, indent=1))
        return _report(results, at, out, argv)
    torch.set_num_threads(1)
    try:
        at, eval_every, plan, overrides = _plan(args)
    except ConfigError as e:
        p.error(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for env_id, seed, explore in plan:
        r = measure(env_id, explore, seed, args.steps, at, overrides, eval_every)
        results.append(r)
        print(f"{env_id} {explore} seed {seed}: coverage {r['coverage']}, eval return {r['eval_return']}, "
              f"rule acted {r['acting_fraction']:.2f}, {r['wall_s']:.0f} s", flush=True)
        (out / "rl.json").write_text(json.dumps({"steps": args.steps, "at": at, "results": results}, indent=1))
    return _report(results, at, out, argv)


def _plan(args) -> tuple[list[int], int, list[tuple[str, int, str]], dict]:
    """The runs of ``args`` (body, seed, exploration) with --at, the evaluation interval and the --set overrides,
    every one checked before the first runs: a :class:`ConfigError` names what is wrong."""
    try:
        at = sorted({int(x) for x in args.at.split(",")})
    except ValueError:
        raise ConfigError(f"--at must be steps separated by commas, such as 2500,5000,10000, got {args.at!r}") \
            from None
    if args.steps < 1 or at[0] < 1 or at[-1] > args.steps:
        raise ConfigError(f"--at = {args.at!r} must be steps in [1, --steps = {args.steps}]")
    eval_every = args.eval_every if args.eval_every is not None else math.gcd(*at)
    if not 1 <= eval_every <= args.steps:
        raise ConfigError(f"--eval-every = {eval_every} must be in [1, --steps = {args.steps}]")
    if args.eval_every is None and eval_every < args.steps // 100:
        raise ConfigError(f"the evaluations would be every gcd(--at) = {eval_every} steps, more than 100 in the "
                          f"run: give --eval-every")
    overrides = parse_set(args.set)
    envs = [e.strip() for e in args.envs.split(",")]
    explores = [e.strip() for e in args.explore.split(",")]
    plan = [(env_id, seed, explore) for env_id in envs for seed in parse_seeds(args.seeds) for explore in explores]
    try:
        import gymnasium as gym
    except ImportError as e:
        raise ConfigError(f"python -m benchmarks.rl needs Stable-Baselines3: pip install 'pitorch[rl]' ({e})") \
            from e
    from pitorch.models.bodies.environment import MissingExtraError
    from pitorch.models.bodies.muscles import provider_module

    for env_id in envs:     # made as train.rl makes it (an unversioned id or module:Env-vN included)
        try:
            provider_module(env_id)      # MyoSuite's bodies are registered when it is imported
        except MissingExtraError as e:
            raise ConfigError(f"--envs: {e}") from e
        try:
            gym.make(env_id).close()
        except Exception as e:      # gymnasium raises several types for an unknown or unusable id
            raise ConfigError(f"--envs: {env_id!r} cannot be made ({type(e).__name__}: {e})") from e
    for env_id, seed, explore in plan:     # every config is refused now, not after the runs before it
        apply_overrides(RLConfig(), {"env_id": env_id, "explore": explore, "seed": seed, "steps": args.steps,
                                     "eval_every": eval_every, **overrides})
    return at, eval_every, plan, overrides


def _report(results: list[dict], at: list[int], out: Path, argv) -> int:
    out.mkdir(parents=True, exist_ok=True)
    text = table(results, at)
    print(text)
    (out / "rl.md").write_text(f"`python -m benchmarks.rl {' '.join(argv or sys.argv[1:])}`\n\n{text}\n")
    figure(results, out / "rl.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
