"""``python -m train.render RUN_DIR``: let a run's final controller drive its body and write an animation.

Loads the controller from the run's checkpoint, puts a body into the first body's final simulator state, lets
the controller drive it (no learning) and renders it with MuJoCo's offscreen renderer: a tracking camera from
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

import numpy as np
import torch

__all__ = ["RenderError", "render_body", "clip_from_world", "write_animation", "main", "CLIP_EVERY"]

CLIP_EVERY = 2
"""The TensorBoard clip of a body run renders every second step (its frame rate is 1 / (2 dt))."""


class RenderError(RuntimeError):
    """The body cannot be rendered here (no OpenGL backend, or not a MuJoCo body)."""


def _renderer(model, width: int, height: int):
    import os

    import mujoco

    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:   # noqa: BLE001 (mujoco raises several kinds when no GL context can be made)
        raise RenderError(f"MuJoCo cannot render offscreen here ({type(exc).__name__}: {exc}); set MUJOCO_GL=egl "
                          f"(or MUJOCO_GL=osmesa) before starting Python (now MUJOCO_GL="
                          f"{os.environ.get('MUJOCO_GL', '<unset>')})") from exc


def _camera(model):
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    size = float(sum(model.geom_rbound[g] for g in range(model.ngeom) if model.geom_bodyid[g] > 0))
    top = float(model.opt.viscosity) > 0     # a body in a fluid moves in the plane: look from above
    cam.distance = (3.0 if top else 1.6) * max(size, 0.5)
    cam.elevation = -90.0 if top else -15.0
    cam.azimuth = 90.0
    return cam


@torch.no_grad()
def render_body(world, controller, steps: int, *, every: int = 2, width: int = 320, height: int = 240,
                progress: bool = False) -> np.ndarray:
    """Drive body 0 of ``world`` (a :class:`models.GymWorld`) with ``controller`` for ``steps`` steps from its
    current state, no learning; returns the frames of every ``every``-th step, (T, height, width, 3) uint8."""
    from tqdm.auto import tqdm

    bodies = world._mujoco_envs()
    if bodies is None:
        raise RenderError(f"{world.env_id} is not a MuJoCo body: nothing to render")
    body = bodies[0]
    renderer = _renderer(body.model, width, height)
    cam = _camera(body.model)
    frames = []
    s = world.state
    try:
        for t in tqdm(range(steps), disable=not progress, desc="render", leave=False):
            s = world.step(controller(s.to(controller.C.dtype)).to(s.dtype))
            if t % every == 0:
                renderer.update_scene(body.data, cam)
                frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def _recenter(model, data) -> None:
    """Move the body horizontally back to the origin of the floor: the root's x/y slide joints (Swimmer, the
    planar runners) or its free joint's x, y (Ant, Humanoid) are set to 0. The rendered floor is finite, and a
    body that has travelled tens of metres would move on an empty background; the dynamics of these bodies do
    not depend on where they stand on the (infinite) physical plane."""
    import mujoco

    for j in range(model.njnt):
        if int(model.jnt_bodyid[j]) != 1:
            continue
        adr, kind = int(model.jnt_qposadr[j]), int(model.jnt_type[j])
        if kind == int(mujoco.mjtJoint.mjJNT_FREE):
            data.qpos[adr:adr + 2] = 0.0
        elif kind == int(mujoco.mjtJoint.mjJNT_SLIDE) and abs(float(model.jnt_axis[j][2])) < 0.5:
            data.qpos[adr] = 0.0


def _body_copy(world, batch_index: int = 0):
    """A one-body GymWorld of the same kind, in body ``batch_index``'s current simulator state moved back to the
    floor's origin (:func:`_recenter`), its noise drawn from a fresh generator (the source world's stream is not
    disturbed)."""
    import mujoco

    from models import GymWorld

    copy = GymWorld(world.env_id, batch=1, seed=world.seed, velocities=world.velocities,
                    velocity_scale=world.velocity_scale, noise=world.noise, noise_rate=world.noise_rate,
                    generator=torch.Generator().manual_seed(world.seed + 7))
    copy.reset()
    src = world._mujoco_envs()[batch_index]
    dst = copy._mujoco_envs()[0]
    mujoco.mj_setState(dst.model, dst.data, world._integration_state(src), mujoco.mjtState.mjSTATE_INTEGRATION)
    _recenter(dst.model, dst.data)
    mujoco.mj_forward(dst.model, dst.data)
    copy.state = copy._sensors(None)
    return copy


def clip_from_world(world, controller, steps: int, *, every: int = CLIP_EVERY, width: int = 320,
                    height: int = 240) -> np.ndarray:
    """Frames of body 0's final behaviour: a copy of the body, driven by ``controller`` from the body's current
    state (the training world itself is not stepped)."""
    copy = _body_copy(world)
    try:
        return render_body(copy, controller, steps, every=every, width=width, height=height)
    finally:
        copy.close()


def write_animation(frames: np.ndarray, path: str | Path, fps: float) -> Path:
    """Write frames (T, H, W, 3) as an animated GIF (looping), or as an MP4 for a .mp4 path."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4":
        try:
            iio.imwrite(path, frames, fps=fps, codec="libx264", plugin="FFMPEG")
        except (ImportError, ValueError, RuntimeError) as exc:
            raise RenderError(f"writing an MP4 needs the FFMPEG plugin of imageio (pip install imageio-ffmpeg): "
                              f"{exc}; or write a .gif") from exc
    else:
        iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
    return path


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
    from models.gym import default_gl

    default_gl()
    args = _parser().parse_args(argv)
    if args.steps < 1 or args.every < 1:
        return _fail(f"--steps and --every must be >= 1, got {args.steps} and {args.every}")
    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        return _fail(f"--size must look like 320x240, got {args.size!r}")
    from .checkpoint import checkpoint_path, load
    from .config import ConfigError, from_dict
    from .experiments import EXPERIMENTS

    path = Path(args.run_dir)
    run_dir = path if (path / "config.json").exists() else path.parent
    if not (run_dir / "config.json").exists():
        return _fail(f"{args.run_dir!r} is not a run directory (no config.json in it or above it)")
    name = run_dir.name.split("__")[0]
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
    state = load(checkpoint_path(vdir))
    setup = exp.build(cfg, variants[variant], torch.Generator().manual_seed(cfg.seed))
    world, controller = setup.world, setup.controller
    if not hasattr(world, "_mujoco_envs"):
        return _fail(f"experiment {name!r} has no MuJoCo body to render")
    try:
        world.load_state_dict(state["world"])   # its set_extra_state resets the envs and restores the bodies
        controller.load_state_dict(state["controller"])
        one = _body_copy(world)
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
