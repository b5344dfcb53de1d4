"""Run an experiment: its variants side by side in sub-directories, checkpoints, figures, summary.json, claims."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from .checkpoint import checkpoint_path, save_text_atomic
from .config import ConfigError, dumps, to_dict
from .experiments import EXPERIMENTS, Experiment
from .loop import Loop
from .tensorboard import RunLogger

__all__ = ["make_run_dir", "run_experiment", "resolve_device"]


def make_run_dir(logdir: str | Path, experiment: str, seed: int) -> Path:
    """``{logdir}/{experiment}__{seed}__{timestamp}`` (CleanRL's naming), made unique with a suffix."""
    base = Path(logdir) / f"{experiment}__{seed}__{int(time.time())}"
    path, k = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{k}")
        k += 1
    path.mkdir(parents=True)
    return path


def resolve_device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"device must be a torch device such as cpu or cuda, got {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} is not available here (torch.cuda.is_available() is False); use cpu")
    return device


def _results(loop: Loop, logger: RunLogger) -> dict:
    res = {k: v for k, v in logger.last.items()}
    norms = [p["controller/normality"] for p in loop.trajectory if "controller/normality" in p]
    if norms:
        res["controller/max_normality"] = max(norms)
    return res


def run_experiment(exp: Experiment | str, cfg, run_dir: str | Path, *, resume: bool = False,
                   progress: bool = True) -> dict:
    """Run (or resume) ``exp`` with ``cfg`` in ``run_dir``; returns the summary (also written as summary.json)."""
    exp = EXPERIMENTS[exp] if isinstance(exp, str) else exp
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_text_atomic(dumps(cfg), run_dir / "config.json")   # on resume: the new steps (and schedule_steps)
    device = resolve_device(cfg.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]
    variants = exp.variants(cfg)
    results, status, t_start = {}, "done", time.perf_counter()
    loop_seconds, env_steps = 0.0, 0
    for name, options in variants:
        vdir = run_dir / name if len(variants) > 1 else run_dir
        if exp.run is not None:
            logger = RunLogger(vdir)
            results[name] = exp.run(cfg, vdir, logger)
            logger.close()
            continue
        generator = torch.Generator().manual_seed(cfg.seed)
        setup = exp.build(cfg, options, generator)
        for module in (setup.world, setup.controller, setup.model):
            module.to(device=device, dtype=dtype)
        for module in (setup.world, setup.model):   # the loop validates what crosses its boundary itself
            if hasattr(module, "check"):
                module.check = False
        loop = Loop(setup, vdir, cfg, progress=progress)
        purge = None
        if resume and checkpoint_path(vdir).exists():
            loop.resume()
            purge = loop.global_step + 1   # events at the checkpoint's step and before it stay
        logger = RunLogger(vdir, purge_step=purge)
        try:
            status = loop.run(cfg.steps, logger)
            if status == "done" and setup.figures is not None:
                for tag, fig in setup.figures(loop).items():
                    if hasattr(fig, "savefig"):
                        logger.figure(tag, fig, loop.global_step)
                    else:   # frames (T, H, W, 3) of a rendered body (train.render.clip_from_world): an animation
                        from .render import CLIP_EVERY

                        logger.animation(tag, fig, loop.global_step, fps=1.0 / (CLIP_EVERY * setup.world.dt))
            results[name] = _results(loop, logger)
            final = {k: v for k, v in results[name].items() if isinstance(v, float)}
            hparams = {k: ",".join(map(str, v)) if isinstance(v, (tuple, list)) else v for k, v in to_dict(cfg).items()}
            logger.hparams(hparams | {"variant": name or exp.name}, final)
        finally:
            logger.close()
            if hasattr(setup.world, "close"):
                setup.world.close()
        loop_seconds += loop.loop_seconds
        env_steps += loop.steps_run * cfg.batch
        if status != "done":
            break
    summary = {
        "experiment": exp.name,
        "status": status,
        "config": to_dict(cfg),
        "wall_time": time.perf_counter() - t_start,
        "env_steps_per_second": env_steps / loop_seconds if loop_seconds > 0 else None,
    }
    if len(variants) == 1:
        summary["scalars"] = results.get(variants[0][0], {})
    else:
        summary["scalars"] = {f"{v}/{k}": x for v, r in results.items() for k, x in r.items()}
        summary["variants"] = results
    distance = {v: r["world/distance"] for v, r in results.items() if "world/distance" in r}
    if distance:
        summary["distance"] = distance[variants[0][0]] if len(variants) == 1 else distance
    if status == "done":
        claims = exp.claims(cfg, results)
        summary["claims"] = [{"claim": c.claim, "measured": c.measured, "holds": c.holds, "status": c.status}
                             for c in claims]
        print(f"\n{exp.name}: the paper's claims beside the measured values")
        for c in claims:
            print(c.line())
    save_text_atomic(json.dumps(summary, indent=2, default=str), run_dir / "summary.json")
    return summary
