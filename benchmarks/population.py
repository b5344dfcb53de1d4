"""Populations against sequential single runs: env-steps/s of P members run as one batched program beside P
single runs (each a population of one) of the same experiment, both by :class:`train.loop.Loop`, logging and
diagnostics included, both timed by the loops' own ``loop_seconds`` in interleaved blocks. A run of P single runs
one after another takes P times one single run's time per step (the runs are independent), so the ratio is
P · t_single / t_population."""

from __future__ import annotations

import statistics
import tempfile

import torch

from .timing import ratio


def bench_config(name: str, steps: int, log_every: int | None = None, **overrides):
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS

    exp = EXPERIMENTS[name]
    variant = {"sweep": "phi", "tanh-chain": "tipi", "swimmer": "tipi", "halfcheetah": "tipi"}[name]
    # checkpoints off the timed path (written only at the end of a block, as in a long run), the experiment's
    # own log_every unless given (10 for the linear and tanh experiments, 100 for the bodies)
    extra = {"clip_steps": 0} if name in ("swimmer", "halfcheetah") else {}
    if log_every is not None:
        extra |= {"log_every": log_every, "histogram_every": 10 * log_every}
    return exp, apply_overrides(exp.config(), {"steps": steps, "variants": variant, "checkpoint_every": 10**9,
                                               **extra, **overrides})


class Timed:
    """A loop and its logger(s), run on for ``k`` more steps per block; timed by the loop's own ``loop_seconds``."""

    def block(self, k: int) -> float:
        before = self.loop.loop_seconds
        self.loop.run(self.loop.global_step + k, self.logger)
        return (self.loop.loop_seconds - before) / k

    def close(self):
        self.logger.close()


def _setup(exp, cfg):
    from pitorch.train.runner import build_setup

    (variant,) = exp.variants(cfg)
    return build_setup(exp, cfg, variant[1], torch.device(cfg.device), getattr(torch, cfg.dtype))


class _Single(Timed):
    def __init__(self, exp, cfg, seed: int, tmp: str):
        from pitorch.train.config import apply_overrides
        from pitorch.train.loop import Loop
        from pitorch.train.tensorboard import RunLogger

        cfg = apply_overrides(cfg, {"seed": seed})
        self.loop = Loop(_setup(exp, cfg), tmp, cfg, progress=False)
        self.logger = RunLogger(tmp)


class TimedPopulation(Timed):
    def __init__(self, exp, cfg, P: int, tmp: str):
        from pathlib import Path

        from pitorch.train.loop import Loop
        from pitorch.train.members import make_members
        from pitorch.train.stacking import stack_setups
        from pitorch.train.tensorboard import RunLogger, RunLoggers

        members = make_members(cfg, population=P)
        setups = [_setup(exp, m.cfg) for m in members]
        self.loop = Loop(stack_setups(setups), tmp, cfg, [m.cfg for m in members], progress=False)
        self.logger = RunLoggers(RunLogger(Path(tmp) / m.name) for m in members)


def population_section(names=("sweep", "tanh-chain"), sizes=(1, 8, 64, 256), *, steps: int = 100,
                       warmup: int = 150, repeats: int = 3, seed: int = 1, sparse_log: int | None = 64,
                       body_sizes=(1, 8, 32)) -> dict:
    """Per experiment and P: seconds per loop step of one single run and of a population of P, and the
    speed-up P · t_single / t_population (env-steps/s of the population over P sequential single runs), at the
    experiments' own ``log_every`` and, for P = ``sparse_log``, also at ``log_every`` = 100 (both sides), which
    shows the share of the members' logging; with the MuJoCo extra also for the swimmer (TiPI, ``body_sizes``
    members of one body each)."""
    rows = []
    plan = [(name, sizes, None) for name in names]
    if sparse_log:
        plan += [(name, (sparse_log,), 100) for name in names]
    if body_sizes:
        try:
            import gymnasium  # noqa: F401
            import mujoco  # noqa: F401
            plan.append(("swimmer", body_sizes, None))
        except ImportError:
            pass
    for name, Ps, log_every in plan:
        exp, cfg = bench_config(name, 10**9, log_every)
        with tempfile.TemporaryDirectory(prefix="bench-pop-") as tmp:
            single = _Single(exp, cfg, seed, tempfile.mkdtemp(dir=tmp))
            single.block(warmup)
            for P in Ps:
                pop = TimedPopulation(exp, cfg, P, tempfile.mkdtemp(dir=tmp))
                pop.block(warmup)
                t_single, t_pop = [], []
                for _ in range(repeats):   # interleaved blocks: the two see the same machine state
                    t_single.append(single.block(steps))
                    t_pop.append(pop.block(steps))
                pop.close()
                ts, tp = statistics.median(t_single), statistics.median(t_pop)
                rows.append({"experiment": name, "P": P, "batch": cfg.batch, "log_every": cfg.log_every,
                             "single_s_per_step": ts,
                             "population_s_per_step": tp, "speedup": ratio(P * ts, tp),
                             "population_env_steps_per_s": P * cfg.batch / tp})
            single.close()
    return {"rows": rows, "steps": steps, "repeats": repeats,
            "note": "single run and population in interleaved blocks of `steps` loop steps after `warmup` steps; "
                    "speedup = P * t_single / t_population; logging every log_every steps included (histograms "
                    "every 10 log_every)"}
