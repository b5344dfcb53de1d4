"""One body at its simulator's speed: ``python -m train --experiment swimmer --batch 1`` against the bare
Swimmer-v5 step and against the same loop written as a plain NumPy script, measured side by side.

Three rates of one run, each the median over repeats that alternate between them:

* **bare**: ``gymnasium.make("Swimmer-v5")`` stepped with fixed actions (the simulator and gymnasium's own
  step, nothing else);
* **pitorch**: :func:`train.runner.run_experiment` of the swimmer at its default settings (all its variants,
  logging every 100 steps, the diagnostics, checkpoints) except the step budget and the end-of-run clip, which
  is rendered after the loop and is not in ``env_steps_per_second``; the rate is that of ``summary.json``;
* **numpy**: the TiPI variant's loop as a plain NumPy script (:func:`benchmarks.numpy_tipi.numpy_swimmer_loop`:
  sensing, the rule, the forward model, the body; no logging).

And the controller's own step alone: :class:`pitorch.optim.TiPI` on one robot with n = m = 2 against the plain
NumPy implementation of the same rule (:class:`benchmarks.numpy_tipi.NumpyTiPI`).
"""

from __future__ import annotations

import tempfile
import time

import numpy as np
import torch

from .numpy_tipi import NumpyTiPI, numpy_swimmer_loop
from .tanh import mujoco_available
from .timing import ratio

__all__ = ["body_section"]


def _bare(env, steps: int) -> float:
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return (time.perf_counter() - t0) / steps


def _pitorch(steps: int, variants: tuple[str, ...] | None) -> dict:
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.runner import run_experiment

    exp = EXPERIMENTS["swimmer"]
    overrides = {"steps": steps, "clip_steps": 0}
    if variants is not None:
        overrides["variants"] = ",".join(variants)
    cfg = apply_overrides(exp.config(), overrides)
    with tempfile.TemporaryDirectory() as d:
        summary = run_experiment(exp, cfg, d, progress=False)
    return {"env_steps_per_s": summary["env_steps_per_second"], "variants": list(cfg.variants)}


def _controller_step(steps: int, seed: int) -> dict:
    """µs per step of pitorch's TiPI and of the plain NumPy TiPI, one robot, n = m = 2, interleaved blocks."""
    from pitorch.optim import TiPI

    rng = np.random.default_rng(seed)
    A, S, b = np.eye(2) + 0.1 * rng.standard_normal((2, 2)), 0.05 * np.eye(2), np.zeros(2)
    xs = [0.3 * rng.standard_normal(2) for _ in range(64)]
    ref = NumpyTiPI(np.eye(2), lr=0.3)
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))

    class Model:   # a forward model object whose tensors stay put, as models.LinearForwardModel's do
        pass

    model = Model()
    model.A, model.S, model.b = (torch.tensor(x) for x in (A, S, b))
    opt = TiPI([C, h], lr=0.3, model=model, check_finite=False)
    ts = [torch.tensor(x)[None] for x in xs]
    times = {"pitorch": [], "numpy": []}
    for _ in range(5):
        t0 = time.perf_counter()
        for i in range(steps):
            opt.step(ts[i % 64])
        times["pitorch"].append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for i in range(steps):
            ref.step(xs[i % 64], A, S, b)
        times["numpy"].append((time.perf_counter() - t0) / steps)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"s_per_step": med, "pitorch_over_numpy": ratio(med["pitorch"], med["numpy"])}


def body_section(*, steps: int = 15000, repeats: int = 3, per_variant: bool = True, seed: int = 0) -> dict:
    """The rates above (repeats alternate bare, numpy, pitorch) and the controller step; skipped, with the
    reason, without MuJoCo."""
    ok, why = mujoco_available()
    if not ok:
        return {"ran": False, "skipped_because": why}
    import gymnasium

    from pitorch.models.bodies import NO_TIME_LIMIT, joint_sensors

    env = gymnasium.make("Swimmer-v5", max_episode_steps=NO_TIME_LIMIT)
    try:
        env.reset(seed=seed)
        joints = joint_sensors(env.unwrapped.model)
        samples = {"bare": [], "numpy": [], "pitorch": []}
        variant_rates: dict[str, list[float]] = {}
        names = None
        for _ in range(max(1, repeats)):
            samples["bare"].append(_bare(env, min(steps, 5000)))
            samples["numpy"].append(numpy_swimmer_loop(env, joints, min(steps, 5000), seed=seed))
            run = _pitorch(steps, None)
            names = run["variants"]
            samples["pitorch"].append(1.0 / run["env_steps_per_s"])
            if per_variant:
                for v in names:
                    variant_rates.setdefault(v, []).append(_pitorch(max(steps // 5, 1), (v,))["env_steps_per_s"])
    finally:
        env.close()
    sec = {k: float(np.median(v)) for k, v in samples.items()}
    rate = {k: 1.0 / v for k, v in sec.items()}
    return {
        "ran": True, "steps": steps, "variants": names, "s_per_step": sec, "env_steps_per_s": rate,
        "pitorch_over_bare": ratio(rate["pitorch"], rate["bare"]),
        "numpy_over_bare": ratio(rate["numpy"], rate["bare"]),
        "pitorch_over_numpy": ratio(rate["pitorch"], rate["numpy"]),
        "variant_over_bare": {v: ratio(float(np.median(r)), rate["bare"]) for v, r in variant_rates.items()},
        "controller_step": _controller_step(max(200, min(steps, 3000)), seed),
        "note": "pitorch: summary.json's env_steps_per_second of the swimmer at its defaults (variants "
                f"{','.join(names or [])}; per variant at steps/5), logging and diagnostics included, no clip; "
                "numpy: the TiPI loop as a plain NumPy script; bare: gymnasium's Swimmer-v5 step",
    }
