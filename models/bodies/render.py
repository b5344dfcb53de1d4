"""Rendering a MuJoCo body: drive a body with a controller from its current state (no learning) and render it
with MuJoCo's offscreen renderer — a tracking camera from above for bodies in a fluid (Swimmer), from the side
otherwise — into frames, a TensorBoard clip, or an animated GIF / MP4 (an MP4 needs
``pip install imageio-ffmpeg``). Rendering needs an OpenGL backend: on a machine without a display set
``MUJOCO_GL=egl`` (the default here when no DISPLAY is set, :func:`models.bodies.default_gl`) or ``osmesa``.
``python -m train.render RUN_DIR`` is the command line around it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .state import integration_state
from .world import GymWorld

__all__ = ["RenderError", "render_body", "body_copy", "recenter", "clip_from_world", "write_animation",
           "CLIP_EVERY"]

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


def _camera(model, world=None):
    """A tracking camera: from above for a body in a fluid, from the side otherwise, at a distance that grows with
    the body's size; for a body with a fixed base and an effector (MyoSuite's arm, the overactuated arm) it
    follows the effector's body from close by."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    if world is not None and world.effector is not None and not world.root.ground:
        cam.trackbodyid = int(model.site_bodyid[world._site])
        cam.distance, cam.elevation, cam.azimuth = 1.2, -25.0, 135.0
        return cam
    cam.trackbodyid = 1
    # the body's own visible geoms: those of the root's subtree, not the scene's, nor MyoSuite's hidden wrapping
    # geoms (groups 3 and above)
    size = float(sum(model.geom_rbound[g] for g in range(model.ngeom)
                     if model.geom_bodyid[g] > 0 and model.body_rootid[model.geom_bodyid[g]] == 1
                     and model.geom_group[g] < 3 and model.geom_rgba[g][3] > 0))
    top = float(model.opt.viscosity) > 0     # a body in a fluid moves in the plane: look from above
    cam.distance = (3.0 if top else 1.6) * max(size, 0.5)
    cam.elevation = -90.0 if top else -15.0
    cam.azimuth = 90.0
    return cam


@torch.no_grad()
def render_body(world, controller, steps: int, *, every: int = 2, width: int = 320, height: int = 240,
                progress: bool = False, learn=None) -> np.ndarray:
    """Drive body 0 of ``world`` (a :class:`models.GymWorld`) with ``controller`` for ``steps`` steps from its
    current state; returns the frames of every ``every``-th step, (T, height, width, 3) uint8. No learning, unless
    ``learn(a, s)`` is given: it is called after each step with the action and the new sensors (DEP, whose C
    comes from its window of recent motion, keeps a body moving only while it learns)."""
    from tqdm.auto import tqdm

    bodies = world.mujoco_envs()
    if bodies is None:
        raise RenderError(f"{world.env_id} is not a MuJoCo body: nothing to render")
    body = bodies[0]
    renderer = _renderer(body.model, width, height)
    cam = _camera(body.model, world)
    frames = []
    s = world.state
    try:
        for t in tqdm(range(steps), disable=not progress, desc="render", leave=False):
            a = controller(s.to(controller.C.dtype))
            s = world.step(a.to(s.dtype))
            if learn is not None:
                learn(a, s)
            if t % every == 0:
                renderer.update_scene(body.data, cam)
                frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def recenter(model, data) -> None:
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


def body_copy(world, batch_index: int = 0):
    """A one-body GymWorld of the same kind, in body ``batch_index``'s current simulator state moved back to the
    floor's origin (:func:`recenter`), its noise drawn from a fresh generator (the source world's stream is not
    disturbed)."""
    import mujoco

    copy = GymWorld(world.env_id, batch=1, seed=world.seed, velocities=world.velocities, orientation=world.orientation,
                    velocity_scale=world.velocity_scale, noise=world.noise, noise_rate=world.noise_rate,
                    generator=torch.Generator().manual_seed(world.seed + 7), env_kwargs=world.env_kwargs,
                    effector=world.effector, actuation=world.actuation, servo_kp=world.servo_kp,
                    servo_kv=world.servo_kv)
    copy.reset()
    if world.muscles:              # the muscle lengths' running ranges: the copy senses as the body does
        copy.length_low.copy_(world.length_low[batch_index:batch_index + 1])
        copy.length_high.copy_(world.length_high[batch_index:batch_index + 1])
    src = world.mujoco_envs()[batch_index]
    dst = copy.mujoco_envs()[0]
    mujoco.mj_setState(dst.model, dst.data, integration_state(src), mujoco.mjtState.mjSTATE_INTEGRATION)
    recenter(dst.model, dst.data)
    mujoco.mj_forward(dst.model, dst.data)
    copy.sense_again()
    return copy


def clip_from_world(world, controller, steps: int, *, every: int = CLIP_EVERY, width: int = 320,
                    height: int = 240) -> np.ndarray:
    """Frames of body 0's final behaviour: a copy of the body, driven by ``controller`` from the body's current
    state (the training world itself is not stepped)."""
    copy = body_copy(world)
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
