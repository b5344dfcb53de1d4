"""``python -m train.render RUN_DIR``: let a run's final controller drive its body and write an animation.

Loads the controller from the run's checkpoint, puts a body into the first body's final simulator state, lets
the controller drive it (no learning) and renders it (:mod:`models.bodies.render`): a tracking camera from
above for bodies in a fluid (Swimmer), from the side otherwise. Writes an animated GIF, or an MP4 when the
name ends in .mp4 (that needs ``pip install imageio-ffmpeg``). Rendering needs an OpenGL backend: on a
machine without a display set ``MUJOCO_GL=egl`` (the default here when no DISPLAY is set) or ``osmesa``.

Examples::

    python -m train.render runs/swimmer__1__1765650000                 # the tipi variant, 300 steps
    python -m train.render runs/swimmer__1__1765650000/dep --steps 600 --out dep.gif
    python -m train.render runs/halfcheetah__pop4__1765650000/seed=2/dep     # a population's member
    python -m train.render runs/myoarm__1__1765650000/dep --learn            # DEP keeps learning as it drives
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a body run's directory, or one of its variant directories")
    p.add_argument("--variant", default=None, help="variant sub-directory (default: tipi, else the first)")
    p.add_argument("--steps", type=int, default=300, help="steps to drive the body (default 300)")
    p.add_argument("--every", type=int, default=2, help="render every k-th step (default 2)")
    p.add_argument("--size", default="320x240", help="frame size WIDTHxHEIGHT (default 320x240)")
    p.add_argument("--out", default=None, help="output file, .gif or .mp4 (default RUN_DIR/VARIANT.gif)")
    p.add_argument("--learn", action="store_true",
                   help="the dep variant keeps learning while it drives the body (a fresh window; without it DEP's "
                        "last C is frozen, and a muscle body soon falls still)")
    return p


def _fail(message: str) -> int:
    print(f"python -m train.render: error: {message}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    from pitorch.models.bodies import default_gl

    default_gl()
    args = _parser().parse_args(argv)
    if args.steps < 1 or args.every < 1:
        return _fail(f"--steps and --every must be >= 1, got {args.steps} and {args.every}")
    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        return _fail(f"--size must look like 320x240, got {args.size!r}")
    from pitorch.models.bodies.render import RenderError, body_copy, render_body, write_animation
    from pitorch.train.checkpoint import CheckpointError, checkpoint_path, experiment_of, load
    from pitorch.train.config import ConfigError, from_dict
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.rule_specs import DEPRule
    from pitorch.train.stacking import member_slice, stack_setups

    path = Path(args.run_dir)
    run_dir = path if (path / "config.json").exists() else path.parent
    if not (run_dir / "config.json").exists():
        return _fail(f"{args.run_dir!r} is not a run directory (no config.json in it or above it)")
    name = experiment_of(run_dir)
    exp = EXPERIMENTS.get(name)
    if exp is None or exp.build is None:
        return _fail(f"cannot tell a body experiment from {run_dir.name!r} (run directories are named "
                     f"{{experiment}}__{{seed}}__{{timestamp}})")
    try:
        cfg = from_dict(exp.config, json.loads((run_dir / "config.json").read_text()))
        variants = dict(exp.variants(cfg))
    except ConfigError as exc:
        return _fail(str(exc))
    if path != run_dir:
        variant = path.name
    elif args.variant is not None:
        variant = args.variant
    else:
        variant = "tipi" if "tipi" in variants else next(iter(variants))
    if variant not in variants:
        return _fail(f"variant {variant!r} was not run; the run has {', '.join(variants)}")
    # a single run's checkpoint holds its member stacked (a population of one); a population member's is its
    # batch's, under the population's .batches/, with the member at its place in the batch
    configs, k, ckpt = [cfg], 0, checkpoint_path(run_dir / variant if len(variants) > 1 else run_dir)
    if (run_dir.parent / "population.json").exists():
        found = _batch_of(run_dir, variant, exp)
        if found is None:
            return _fail(f"{run_dir.name!r} is not a member of the population in {str(run_dir.parent)!r}")
        configs, k, ckpt = found
    if not ckpt.exists():
        return _fail(f"no checkpoint at {ckpt}")
    try:
        state = load(ckpt)
    except CheckpointError as exc:
        return _fail(str(exc))
    setups = [exp.build(c, variants[variant], torch.Generator().manual_seed(c.seed)) for c in configs]
    if not hasattr(setups[k].world, "mujoco_envs"):
        return _fail(f"experiment {name!r} has no MuJoCo body to render")
    stacked = stack_setups(setups)
    world, controller = stacked.world.worlds[k], setups[k].controller
    try:
        stacked.world.load_state_dict(state["world"])   # set_extra_state resets the envs, restores the bodies
        stacked.controller.load_state_dict(state["controller"])
        member_slice(stacked.controller, controller, k)
        one = body_copy(world)
    finally:
        stacked.world.close()
    learn = None
    if args.learn:
        rule = setups[k].rule
        if variant != "dep" or not isinstance(rule, DEPRule):
            one.close()
            return _fail(f"--learn drives the dep variant only (its rule needs no forward model), not {variant!r}")
        from pitorch.optim import DEP

        optimizer = DEP(rule.params, **rule.settings)   # member k's own C and h, from its record

        def learn(a, s):
            with torch.no_grad():
                optimizer.step(s.to(controller.C.dtype), a)
    try:
        frames = render_body(one, controller, args.steps, every=args.every, width=width, height=height,
                             progress=True, learn=learn)
        out = write_animation(frames, args.out or (run_dir / f"{variant or name}.gif"), 1.0 / (one.dt * args.every))
    except RenderError as exc:
        return _fail(str(exc))
    finally:
        one.close()
    print(f"{out}: {len(frames)} frames of {variant or name} at step {state['step']} "
          f"({args.steps} steps, {args.steps * one.dt:.1f} simulated s)")
    return 0


def _batch_of(member_dir: Path, variant: str, exp):
    """For a population member's directory: the configs of the members of its batch, the member's place in it,
    and the batch's checkpoint (the batches as :func:`train.runner.run_population` formed them)."""
    from pitorch.train.checkpoint import checkpoint_path
    from pitorch.train.config import from_dict
    from pitorch.train.members import groups, members_from_records

    pop_dir = member_dir.parent
    pop = json.loads((pop_dir / "population.json").read_text())
    base = from_dict(exp.config, json.loads((pop_dir / "config.json").read_text()))
    members = members_from_records(base, pop["members"])
    failed = pop.get("failed", {})
    for gi, idx in enumerate(groups(members)):
        active = [j for j in idx if members[j].name not in failed]
        names = [members[j].name for j in active]
        if member_dir.name in names:
            batch = pop_dir / ".batches" / f"{variant or exp.name}-{gi}"
            return [members[j].cfg for j in active], names.index(member_dir.name), checkpoint_path(batch)
    return None


if __name__ == "__main__":
    sys.exit(main())
