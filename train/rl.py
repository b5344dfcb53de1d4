"""python -m train.rl: an off-policy agent of Stable-Baselines3 (SAC or TD3) on a MuJoCo body, with self-organized
exploration (DEP, TiPI or Sox, pitorch.train.explore), pink action noise (Eberhard et al., ICLR 2023) or the
algorithm's own noise, watched in TensorBoard.

    python -m train.rl --env HalfCheetah-v5 --algo sac --explore dep --steps 20000 --seed 1 --logdir runs
    python -m train.rl --env Ant-v5 --explore tipi --set prefill=10000 --set probability=0.02
    python -m train.rl --env myoArmReachRandom-v0 --explore dep      # a MyoSuite muscle body (pitorch[myo])

The run directory (runs/rl__{env}__{explore}__{seed}__{timestamp}) gets SB3's TensorBoard curves (rollout/
ep_rew_mean: the training return; eval/mean_reward: the agent's own deterministic policy, no intervention;
train/*), buffer/coverage (distinct 1 m cells of the root's x, y visited by the states in the replay buffer,
x alone for a planar body; for a body with a fixed base, the distinct 2 cm cells of its effector, e.g. the arm's
fingertip) and explore/acting_fraction, config.json and summary.json (the final values). Needs
pip install 'pitorch[rl]' (and pitorch[myo] for MyoSuite's bodies).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pitorch.models.bodies.environment import MissingExtraError
from pitorch.train.checkpoint import save_text_atomic
from pitorch.train.config import ConfigError, apply_overrides, doc, dumps, parse_set, to_dict
from pitorch.train.runner import make_run_dir

EXPLORE = ("none", "dep", "tipi", "pink", "sox")
ALGOS = ("sac", "td3")
PINK_STREAM = 0x70696E6B   # "pink": the pink noise's generator is a stream of the run's seed of its own
EVAL_SEED = 10_000         # the evaluation episodes' starts are seeded from seed + EVAL_SEED


@dataclass
class RLConfig:
    """What python -m train.rl runs (--set key=value for any field)."""

    env_id: str = doc("HalfCheetah-v5", "the gymnasium MuJoCo body")
    algo: str = doc("sac", "the off-policy algorithm of Stable-Baselines3", choices=ALGOS)
    explore: str = doc("dep", "the exploration: none (the algorithm's own), dep, tipi, sox (self-organized), "
                              "pink (pink action noise)", choices=EXPLORE)
    steps: int = doc(20000, "environment steps of training", lambda x: x > 0)
    seed: int = doc(1, "seed of the agent, the environments and the exploration (numpy's range)",
                    lambda x: 0 <= x < 2**32)
    prefill: int = doc(5000, "dep, tipi, sox: steps at the start where the rule alone acts", lambda x: x >= 0)
    probability: float = doc(0.01, "dep, tipi, sox: after the prefill, the probability per step that the rule takes "
                                   "over", lambda x: 0 <= x <= 1)
    length: int = doc(20, "dep, tipi, sox: the steps of each take-over", lambda x: x >= 1)
    learning_starts: int = doc(1000, "steps before the agent's gradient updates start (SB3's learning_starts; "
                                     "its own warm-up acts uniformly at random, where no rule acts)",
                               lambda x: x >= 0)
    pink_sigma: float = doc(0.1, "pink: the noise's scale for TD3 (SAC's pink noise keeps its learned scale)",
                            lambda x: x >= 0)
    sensor_noise: float = doc(-1.0, "dep, tipi, sox: the coloured noise on the sensors (-1: the body's default, 0.1 "
                                    "on joint angles, 0.01 on a muscle body's normalized lengths)",
                              lambda x: x == -1 or x >= 0)
    dep_kappa: float = doc(0.0, "DEP's kappa (0: the body's default, 1 for torque joints, depRL's 100 for muscles)",
                           lambda x: x >= 0)
    dep_tau: int = doc(20, "DEP's window of lags", lambda x: x >= 3)
    dep_time_dist: int = doc(0, "DEP's theta (0: the body's default, 8 for torque joints, depRL's 5 for muscles)",
                             lambda x: x >= 0)
    tipi_lr: float = doc(0.3, "TiPI's epsilon_C", lambda x: x >= 0)
    sox_lr: float = doc(0.1, "Sox's epsilon_C", lambda x: x >= 0)
    eval_every: int = doc(5000, "steps between evaluations of the deterministic policy (0: none)", lambda x: x >= 0)
    eval_episodes: int = doc(3, "episodes per evaluation", lambda x: x >= 1)
    episode_steps: int = doc(0, "steps of an episode (gymnasium's time limit; 0: the environment's registered one, "
                                "1000 for gymnasium's MuJoCo bodies, 150 for MyoSuite's arm)", lambda x: x >= 0)
    log_every: int = doc(1000, "steps between the points of the curves", lambda x: x >= 1)


class MissingRL(ImportError):
    pass


def exploration_for(cfg: RLConfig):
    """The :class:`~pitorch.train.explore.Exploration` of ``cfg`` (for ``none`` and ``pink``: one that never acts
    and only measures the buffer's coverage)."""
    from pitorch.train.explore import Exploration

    if cfg.explore in ("dep", "tipi", "sox"):
        return Exploration(cfg.explore, prefill=cfg.prefill, probability=cfg.probability, length=cfg.length,
                           sensor_noise=None if cfg.sensor_noise == -1 else cfg.sensor_noise,
                           kappa=cfg.dep_kappa or None, tau=cfg.dep_tau, time_dist=cfg.dep_time_dist or None,
                           lr=cfg.tipi_lr, sox_lr=cfg.sox_lr, seed=cfg.seed)
    return Exploration(None, seed=cfg.seed)


def make_env(cfg: RLConfig):
    """The task's environment: ``gym.make`` with the run's time limit (its registered one for ``episode_steps`` 0)."""
    import gymnasium as gym

    from pitorch.models.bodies.muscles import quiet_making

    with quiet_making(cfg.env_id):
        return gym.make(cfg.env_id, **({"max_episode_steps": cfg.episode_steps} if cfg.episode_steps else {}))


def episode_length(env) -> int:
    """The made environment's time limit (the pink noise's series length), 1000 where it has none."""
    spec = getattr(env, "spec", None)
    return int(getattr(spec, "max_episode_steps", None) or 1000)


def build(cfg: RLConfig):
    """The agent of ``cfg``, with its exploration attached."""
    try:
        import gymnasium as gym
        import stable_baselines3 as sb3
        if cfg.explore == "pink":
            import pink  # noqa: F401
    except ImportError as e:
        raise MissingRL(f"python -m train.rl needs Stable-Baselines3 (and pink-noise-rl for pink): "
                        f"pip install 'pitorch[rl]' ({e})") from e
    from pitorch.models.bodies.muscles import provider_module
    from pitorch.train.explore import exploring

    provider_module(cfg.env_id)          # MyoSuite registers its bodies when imported (MissingExtraError if absent)
    try:
        env = make_env(cfg)
    except Exception as e:   # gymnasium raises several types for an unknown or unusable id
        raise ConfigError(f"env_id {cfg.env_id!r} cannot be made: {type(e).__name__}: {e}") from e
    if not isinstance(env.action_space, gym.spaces.Box) or len(env.action_space.shape) != 1:
        env.close()
        raise ConfigError(f"env_id {cfg.env_id!r} has the action space {env.action_space}: SAC and TD3 need "
                          f"continuous actions (a one-dimensional Box)")
    algorithm = {"sac": sb3.SAC, "td3": sb3.TD3}[cfg.algo]
    m = env.action_space.shape[0]
    kwargs = {}
    # the pink noise's own generator, seeded from the run's seed (unseeded, pink-noise-rl draws from the OS)
    pink_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, PINK_STREAM]))
    if cfg.explore == "pink" and cfg.algo == "td3":
        from pink import PinkActionNoise

        kwargs["action_noise"] = PinkActionNoise(cfg.pink_sigma, episode_length(env), m, rng=pink_rng)
    model = exploring(algorithm)("MlpPolicy", env, seed=cfg.seed, learning_starts=cfg.learning_starts,
                                 exploration=exploration_for(cfg), verbose=0, **kwargs)
    if cfg.explore == "pink" and cfg.algo == "sac":
        from pink import PinkNoiseDist

        model.actor.action_dist = PinkNoiseDist(episode_length(env), m, rng=pink_rng)
    return model


def run(cfg: RLConfig, run_dir: Path, progress: bool = True, model=None):
    """Train the agent of ``cfg`` (``model``, as :func:`build` made it, or a new one) into ``run_dir``, its
    logger writing there; returns the summary (also written as summary.json) and the trained agent."""
    from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
    from stable_baselines3.common.logger import configure

    save_text_atomic(dumps(cfg), run_dir / "config.json")
    model = model if model is not None else build(cfg)
    model.set_logger(configure(str(run_dir), ["tensorboard"]))

    class DumpEvery(BaseCallback):
        """Writes the logged values every ``log_every`` steps (SB3's off-policy loop writes them at episode ends
        only)."""

        def _on_step(self) -> bool:
            if self.num_timesteps % cfg.log_every == 0:
                self.logger.dump(self.num_timesteps)
            return True

    class Progress(BaseCallback):
        """A tqdm bar over the environment steps."""

        def _on_training_start(self) -> None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=cfg.steps, unit="step", desc=f"{cfg.algo} {cfg.explore}", disable=not progress)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    callbacks = [DumpEvery(), Progress()]
    if cfg.eval_every > 0:
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv

        eval_env = DummyVecEnv([lambda: Monitor(make_env(cfg))])
        eval_env.seed(cfg.seed + EVAL_SEED)   # unseeded, SB3's evaluation episodes start from the OS's entropy
        callbacks.append(EvalCallback(eval_env, eval_freq=cfg.eval_every, n_eval_episodes=cfg.eval_episodes,
                                      deterministic=True, verbose=0))
    t0 = time.perf_counter()
    model.learn(cfg.steps, callback=callbacks, log_interval=1)
    values = {k: float(v) for k, v in model.logger.name_to_value.items() if isinstance(v, (int, float))}
    ex = model.exploration
    values |= {"buffer/coverage": ex.coverage(), "explore/acting_fraction": ex.acting_fraction()}
    if cfg.eval_every > 0 and cfg.eval_every <= cfg.steps:
        values["eval/mean_reward"] = float(callbacks[2].last_mean_reward)
    if model.ep_info_buffer:
        values["rollout/ep_rew_mean"] = float(sum(e["r"] for e in model.ep_info_buffer) / len(model.ep_info_buffer))
    summary = {"experiment": "rl", "config": to_dict(cfg), "steps": int(model.num_timesteps),
               "wall_time": time.perf_counter() - t0, "scalars": values}
    save_text_atomic(json.dumps(summary, indent=2), run_dir / "summary.json")
    return summary, model


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.rl", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", help="the gymnasium MuJoCo body (default HalfCheetah-v5)")
    parser.add_argument("--algo", help="sac (default) or td3")
    parser.add_argument("--explore", help="none, dep (default), tipi, sox or pink")
    parser.add_argument("--steps", type=int, help="environment steps (default 20000)")
    parser.add_argument("--seed", type=int, help="seed (default 1)")
    parser.add_argument("--logdir", default="runs", help="where the run directory goes (default runs)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any field of the config (--list shows them)")
    parser.add_argument("--list", action="store_true", help="show the config's fields and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.list:
        from pitorch.train.config import describe

        print("\n".join(describe(RLConfig)))
        return 0
    try:
        given = {"env_id": args.env, "algo": args.algo, "explore": args.explore, "steps": args.steps,
                 "seed": args.seed}
        cfg = apply_overrides(RLConfig(), {k: v for k, v in given.items() if v is not None} | parse_set(args.set))
        model = build(cfg)                # everything that can be refused is refused before a run directory exists
        run_dir = make_run_dir(args.logdir, f"rl__{cfg.env_id.replace('/', '-')}__{cfg.explore}", cfg.seed)
    except (ConfigError, MissingRL, MissingExtraError, ValueError) as e:
        print(f"python -m train.rl: error: {e}", file=sys.stderr)
        return 2
    print(f"rl: {cfg.algo} on {cfg.env_id}, exploration {cfg.explore}: logging to {run_dir}")
    summary, _ = run(cfg, run_dir, progress=not args.no_progress, model=model)
    sc = summary["scalars"]
    print(f"summary: {run_dir / 'summary.json'}  ({summary['wall_time']:.1f} s)\n"
          f"  buffer/coverage {sc['buffer/coverage']:g}, explore/acting_fraction {sc['explore/acting_fraction']:.3f}"
          + (f", eval/mean_reward {sc['eval/mean_reward']:.1f}" if "eval/mean_reward" in sc else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
