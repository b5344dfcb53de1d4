"""``python -m train.render RUN_DIR``: let a run's final controller drive its body and write an animation.

Loads the controller from the run's checkpoint, puts a body into the first body's final simulator state, lets
the controller drive it (no learning) and renders it (:mod:`models.bodies.render`): a tracking camera from
above for bodies in a fluid (Swimmer), from the side otherwise. Writes an animated GIF, or an MP4 when the
name ends in .mp4 (that needs ``pip install imageio-ffmpeg``). Rendering needs an OpenGL backend: on a
machine without a display set ``MUJOCO_GL=egl`` (the default here when no DISPLAY is set) or ``osmesa``.

Examples::

    python -m train.render runs/swimmer__1__1765650000                 # the tipi variant, 300 steps
    python -m train.render runs/swimmer__1__1765650000/dep --steps 600 --out dep.gif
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
    return p


def _fail(message: str) -> int:
    print(f"python -m train.render: error: {message}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    from models.bodies import default_gl

    default_gl()
    args = _parser().parse_args(argv)
    if args.steps < 1 or args.every < 1:
        return _fail(f"--steps and --every must be >= 1, got {args.steps} and {args.every}")
    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        return _fail(f"--size must look like 320x240, got {args.size!r}")
    from models.bodies.render import RenderError, body_copy, render_body, write_animation

    from .checkpoint import CheckpointError, checkpoint_path, experiment_of, load
    from .config import ConfigError, from_dict
    from .experiments import EXPERIMENTS
    from .stacking import member_slice, stack_setups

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
    vdir = run_dir / variant if len(variants) > 1 else run_dir
    if not checkpoint_path(vdir).exists():
        return _fail(f"no checkpoint in {vdir}")
    try:
        state = load(checkpoint_path(vdir))
    except CheckpointError as exc:
        return _fail(str(exc))
    setup = exp.build(cfg, variants[variant], torch.Generator().manual_seed(cfg.seed))
    if not hasattr(setup.world, "mujoco_envs"):
        return _fail(f"experiment {name!r} has no MuJoCo body to render")
    # the checkpoint is the loop's: the run's member stacked (a population of one); member 0 is the run
    stacked = stack_setups([setup])
    world, controller = stacked.world.worlds[0], setup.controller
    try:
        stacked.world.load_state_dict(state["world"])   # set_extra_state resets the envs, restores the bodies
        stacked.controller.load_state_dict(state["controller"])
        member_slice(stacked.controller, controller, 0)
        one = body_copy(world)
    finally:
        world.close()
    try:
        frames = render_body(one, controller, args.steps, every=args.every, width=width, height=height,
                             progress=True)
        out = write_animation(frames, args.out or (run_dir / f"{variant or name}.gif"), 1.0 / (one.dt * args.every))
    except RenderError as exc:
        return _fail(str(exc))
    finally:
        one.close()
    print(f"{out}: {len(frames)} frames of {variant or name} at step {state['step']} "
          f"({args.steps} steps, {args.steps * one.dt:.1f} simulated s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
