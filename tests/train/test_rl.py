"""Self-organized exploration for Stable-Baselines3 (pitorch.train.explore, python -m train.rl): the switch's
statistics, the replay buffer's executed actions, evaluation without intervention, a rule that learns while the
agent acts, reproducibility, and the command line."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT

from pitorch.train.explore import Exploration, Intervention, exploring

sb3 = pytest.importorskip("stable_baselines3", reason="the rl extra (pip install 'pitorch[rl]')")
gym = pytest.importorskip("gymnasium")


class Recorder(gym.Wrapper):
    """Keeps every action the environment was stepped with."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, dtype=np.float64))
        return self.env.step(action)


def _agent(exploration, seed=3, steps=0, env=None, **kwargs):
    env = env if env is not None else gym.make("Swimmer-v5", max_episode_steps=100)
    model = exploring(sb3.SAC)("MlpPolicy", env, seed=seed, learning_starts=50, exploration=exploration,
                               buffer_size=5000, batch_size=32, **kwargs)
    if steps:
        model.learn(steps)
    return model


def test_switch_acts_for_p_l_over_1_plus_p_l_of_the_steps():
    p, length, n = 0.02, 10, 20000
    schedule = Intervention(prefill=0, probability=p, length=length, generator=np.random.default_rng(7))
    acts = np.array([schedule(t) for t in range(n)])
    acted = int(acts.sum())
    rate = p * length / (1 + p * length)
    assert schedule.rate == pytest.approx(rate)
    # every stretch is exactly L steps (the last may be cut off by the end), and follows a step of the agent's
    edges = np.flatnonzero(np.diff(np.r_[0, acts.astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    assert (runs[:-1] == length).all() and 1 <= runs[-1] <= length and edges[0] > 0
    # each of the agent's steps starts a stretch with probability p: a binomial count, within 4 of its sd
    draws, starts = n - acted, len(runs)
    assert abs(starts - p * draws) < 4 * math.sqrt(draws * p * (1 - p))
    # so the stretches make the acted steps dependent: their error is L times the starts'
    assert abs(acted - rate * n) < 4 * length * math.sqrt(n / (1 / p + length))


def test_prefill_acts_first_then_the_agent():
    schedule = Intervention(prefill=30, probability=0.0, length=5)
    assert [schedule(t) for t in range(40)] == [True] * 30 + [False] * 10


@pytest.mark.parametrize("args, message", [({"prefill": -1}, "prefill"), ({"probability": 1.5}, "probability"),
                                           ({"length": 0}, "length")])
def test_bad_schedule_is_named(args, message):
    with pytest.raises(ValueError, match=message):
        Intervention(**args)


def test_replay_buffer_holds_the_executed_actions():
    env = Recorder(gym.make("Swimmer-v5", max_episode_steps=100))
    model = _agent(Exploration("dep", prefill=60, probability=0.1, length=5), env=env, steps=200)
    executed = np.array(env.actions)                          # Swimmer's actions are on [-1, 1]: scaled = executed
    stored = model.replay_buffer.actions[:200, 0]
    np.testing.assert_allclose(stored, executed, atol=1e-6)
    ex = model.exploration
    assert ex.steps == 200 and 60 < ex.rule_steps < 200
    assert np.abs(executed[60:]).max() > 0                     # the agent and the rule both acted


def test_evaluation_uses_the_agents_own_policy():
    model = _agent(Exploration("dep", prefill=100, probability=0.5, length=10), steps=120)
    steps = model.exploration.steps
    obs, _ = model.env.envs[0].reset(seed=0)
    got, _ = model.predict(obs, deterministic=True)
    with torch.no_grad():
        own = model.policy.actor(torch.as_tensor(obs[None], dtype=torch.float32), deterministic=True).numpy()[0]
    np.testing.assert_allclose(got, model.policy.unscale_action(own), atol=1e-6)
    from stable_baselines3.common.evaluation import evaluate_policy

    evaluate_policy(model, gym.make("Swimmer-v5", max_episode_steps=50), n_eval_episodes=1, deterministic=True)
    assert model.exploration.steps == steps                    # no intervention, not even a step counted


def test_the_rule_keeps_learning_while_the_agent_acts():
    model = _agent(Exploration("dep", prefill=0, probability=0.0), steps=150)
    ex = model.exploration
    assert ex.rule_steps == 0
    C = ex.controller.C.detach()
    assert torch.isfinite(C).all() and C.abs().max() > 0        # DEP's C from the sensors the agent moved


class SensorRecord(Exploration):
    """Keeps what the bodies sensed at every step."""

    def sensors(self):
        s = super().sensors()
        self.seen = [*getattr(self, "seen", []), s.clone()]
        return s


def test_sox_learns_from_the_agents_steps_too():
    """Sox's time-loop error takes the action that was sent, whoever sent it: while the agent alone acts, its
    controller and its model learn every transition (x_{t-1}, y_{t-1}, x_t), Sox first, as the body experiments'
    Sox with its own model does when fed the same stream."""
    from pitorch.optim import Sox
    from pitorch.train.experiments.bodies import BodyConfig
    from pitorch.train.experiments.tanh import sox_model

    model = _agent(SensorRecord("sox", prefill=0, probability=0.0), steps=150)
    ex = model.exploration
    assert ex.rule_steps == 0 and int(ex.optimizer.state[ex.controller.C]["step"]) == 148
    assert int(ex.model.n_updates) == 148           # every transition but the one across the episode's end
    x = torch.cat(ex.seen)                                                    # (150, n)
    y = torch.as_tensor(model.replay_buffer.actions[:150, 0], dtype=torch.float64)   # the executed actions
    body = BodyConfig()
    replay = sox_model(body, x.shape[1], y.shape[1])
    C = torch.nn.Parameter(body.c0 * torch.eye(y.shape[1], x.shape[1], dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(y.shape[1], dtype=torch.float64))
    sox = Sox([C, h], lr=body.sox_lr, model=replay, log_error=body.sox_log_error)
    for t in range(1, 150):
        if t != 100:                                # step 100 starts the second episode
            sox.step(x[t - 1:t], y[t - 1:t], x[t:t + 1])
            replay.learn(x[t - 1:t], y[t - 1:t], x[t:t + 1])
    torch.testing.assert_close(ex.controller.C.detach(), C.detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(ex.model.A, replay.A, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(ex.model.S, replay.S, rtol=1e-10, atol=1e-12)
    assert not torch.equal(C.detach(), torch.eye(*C.shape, dtype=C.dtype))


def test_the_explorations_defaults_are_the_bodies():
    """Exploration's rules run with the body experiments' defaults (which the body tables measured)."""
    from pitorch.train.experiments.bodies import BodyConfig

    body, ex = BodyConfig(), Exploration("sox")
    assert ex.dep_args == {"kappa": body.dep_kappa, "tau": body.dep_tau, "time_dist": body.dep_time_dist,
                           "bias_rate": body.dep_bias_rate}
    assert ex.tipi_args == {"lr": body.lr, "tau": body.tau}
    assert (ex.model_lr, ex.model_s0, ex.sox_lr, ex.sox_model_lr) == (body.model_lr, body.model_s0, body.sox_lr,
                                                                      body.sox_model_lr)
    assert (ex.sensor_noise, ex.noise_rate) == (body.sensor_noise, body.noise_color)
    assert body.sox_extended and body.sox_log_error


def test_tipi_explores_and_its_model_learns():
    model = _agent(Exploration("tipi", prefill=80, probability=0.05, length=10), steps=150)
    ex = model.exploration
    # the model learns every executed transition but the one across the episode's end at step 100
    assert ex.rule_steps >= 80 and int(ex.model.n_updates) == 148
    assert not torch.equal(ex.model.A, torch.eye(*ex.model.A.shape, dtype=ex.model.A.dtype))


def test_a_seeded_run_is_reproducible():
    def once(seed=5):
        model = _agent(Exploration("dep", prefill=40, probability=0.1, length=5), seed=seed, steps=100)
        return model.replay_buffer.actions[:100].copy(), model.replay_buffer.observations[:100].copy()

    (a1, o1), (a2, o2) = once(), once()
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(a1, once(6)[0])       # the seed reaches the agent


def test_the_explorations_seed_reaches_the_rules_noise():
    def rule_actions(seed):
        model = _agent(Exploration("sox", prefill=40, seed=seed), seed=5, steps=40)
        return model.replay_buffer.actions[:40].copy()

    first = rule_actions(7)
    np.testing.assert_array_equal(first, rule_actions(7))
    assert not np.array_equal(first, rule_actions(8))      # the same agent and body, another sensor noise


def test_a_second_learn_call_learns_no_transition_across_the_reset():
    model = _agent(Exploration("sox", prefill=0, probability=0.0), steps=50)
    model.learn(30)                                  # SB3 resets the environment: 30 new steps, 29 transitions
    assert int(model.exploration.model.n_updates) == 49 + 29


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_a_seeded_pink_noise_run_is_reproducible(algo):
    """Pink noise draws from its own generator, seeded from the run's seed (pink-noise-rl's default draws from
    the OS, which made the pink runs of one seed differ)."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.rl import RLConfig, build

    def once(seed):
        cfg = apply_overrides(RLConfig(), {"env_id": "Swimmer-v5", "explore": "pink", "algo": algo, "seed": seed,
                                           "episode_steps": 60, "learning_starts": 40})
        model = build(cfg)
        model.learn(120)
        return model.replay_buffer.actions[:120].copy()

    first = once(4)
    np.testing.assert_array_equal(first, once(4))
    assert not np.array_equal(first[40:], once(5)[40:])


def test_a_seeded_runs_evaluation_repeats(tmp_path):
    """The evaluation episodes start from a seeded state (SB3 leaves its evaluation env unseeded, so the headline
    return of one seed differed from run to run while the training repeated)."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.rl import RLConfig, run

    cfg = apply_overrides(RLConfig(), {"env_id": "Swimmer-v5", "steps": 200, "seed": 3, "eval_every": 200,
                                       "eval_episodes": 2, "episode_steps": 50, "prefill": 100,
                                       "learning_starts": 100})
    for d in "ab":
        (tmp_path / d).mkdir()
    (a, _), (b, _) = (run(cfg, tmp_path / d, progress=False) for d in "ab")
    assert a["scalars"]["eval/mean_reward"] == b["scalars"]["eval/mean_reward"]


def test_a_short_cli_run_writes_the_curves_and_the_summary(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = subprocess.run([sys.executable, "-m", "train.rl", "--env", "Swimmer-v5", "--steps", "500", "--seed", "2",
                          "--logdir", str(tmp_path), "--no-progress", "--set", "eval_every=250", "--set",
                          "eval_episodes=1", "--set", "episode_steps=100", "--set", "log_every=100", "--set",
                          "prefill=200", "--set", "learning_starts=100"], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    assert out.returncode == 0, out.stderr
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.startswith("rl__Swimmer-v5__dep__2__"), out.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    sc = summary["scalars"]
    assert summary["steps"] == 500 and 0.4 <= sc["explore/acting_fraction"] <= 1
    assert {"buffer/coverage", "eval/mean_reward", "rollout/ep_rew_mean"} <= set(sc)
    ea = EventAccumulator(str(run_dir))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {"buffer/coverage", "explore/acting_fraction", "eval/mean_reward", "rollout/ep_rew_mean"} <= tags
    assert {100, 200, 300, 400, 500} <= {e.step for e in ea.Scalars("buffer/coverage")}   # and the evaluations


@pytest.mark.parametrize("args, message", [(["--explore", "nope"], "explore must be one of"),
                                           (["--set", "probability=2"], "probability = 2.0 is out of range"),
                                           (["--env", "Nope-v1"], "env_id 'Nope-v1' cannot be made"),
                                           (["--algo", "ppo"], "algo must be one of sac, td3"),
                                           (["--env", "CartPole-v1"], "SAC and TD3 need continuous actions"),
                                           (["--set", "seed=4294967296"], "seed = 4294967296 is out of range")])
def test_bad_cli_exits_2(args, message, tmp_path, capsys):
    from pitorch.train.rl import main

    assert main([*args, "--logdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_a_logdir_that_cannot_hold_a_run_exits_2(tmp_path, capsys):
    from pitorch.train.rl import main

    (tmp_path / "file").write_text("")
    assert main(["--env", "Swimmer-v5", "--logdir", str(tmp_path / "file")]) == 2
    err = capsys.readouterr().err
    assert "logdir" in err and "cannot hold a run directory" in err and "Traceback" not in err


def test_without_the_extra_the_error_names_it(monkeypatch, tmp_path, capsys):
    from pitorch.train.rl import main

    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    assert main(["--logdir", str(tmp_path)]) == 2
    assert "pip install 'pitorch[rl]'" in capsys.readouterr().err


def test_a_saved_agent_loads_and_explores_again(tmp_path):
    """SB3's save/load: the exploration (which holds the bodies' MuJoCo data) is not saved; a loaded agent gets a
    fresh one, attached to the env it is given, and trains on."""
    model = _agent(Exploration("dep", prefill=20), steps=60)
    model.save(tmp_path / "agent.zip")
    loaded = exploring(sb3.SAC).load(tmp_path / "agent.zip", env=gym.make("Swimmer-v5", max_episode_steps=100))
    assert loaded.exploration.attached and loaded.exploration.steps == 0
    loaded.learn(30)
    assert loaded.exploration.steps == 30


# ---- muscle bodies (MyoSuite) and the overactuated arm ------------------------------------------------------

def _myo_env():
    import importlib.util
    import warnings

    if importlib.util.find_spec("myosuite") is None:
        pytest.skip("needs the myo extra (MyoSuite)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import myosuite  # noqa: F401
    return gym.make("myoElbowPose1D6MRandom-v0", max_episode_steps=100)


def test_dep_explores_a_muscle_body_from_its_normalized_lengths():
    """On MyoSuite's elbow (6 muscles): the sensors are the lengths normalized as depRL does, M = -1, and the
    arguments left to the body take the muscle experiments' defaults (kappa 100, theta 5, noise 0.01)."""
    from pitorch.models.bodies.muscles import normalize_lengths
    from pitorch.train.experiments.muscles import MuscleConfig

    model = _agent(Exploration("dep", prefill=60, probability=0.0), env=_myo_env(), steps=60)
    ex, body = model.exploration, MuscleConfig()
    assert ex.muscles and ex.joints is None
    assert (ex.dep_args["kappa"], ex.dep_args["time_dist"], ex.sensor_noise) == (body.dep_kappa, body.dep_time_dist,
                                                                                 body.sensor_noise)
    assert torch.equal(ex.optimizer.inverse_model, -torch.eye(6, dtype=torch.float64))
    low, high = ex.length_low.copy(), ex.length_high.copy()
    lengths = np.stack([b.data.actuator_length for b in ex.bodies])
    ex.sensor_noise = 0.0
    np.testing.assert_array_equal(ex.sensors().numpy(), normalize_lengths(lengths, low, high))
    assert float(torch.linalg.matrix_norm(ex.controller.C)) > 0     # DEP has seen the lengths move


def test_an_explicit_kappa_stays_on_a_muscle_body():
    model = _agent(Exploration("dep", kappa=7.0, prefill=10), env=_myo_env(), steps=10)
    assert model.exploration.dep_args["kappa"] == 7.0 and model.exploration.sensor_noise == 0.01


def test_the_buffer_coverage_of_a_fixed_base_counts_its_effector_cells():
    """The overactuated arm does not travel: its buffer's coverage is the hand's distinct 2 cm cells."""
    import pitorch.models.bodies.arm  # noqa: F401
    from pitorch.models.bodies.measures import effector_coverage

    env = gym.make("pitorch/OveractuatedArm-v0", actuators_per_joint=3, max_episode_steps=100)
    model = _agent(Exploration("dep", prefill=80, kappa=100.0), env=env, steps=80)
    ex = model.exploration
    assert ex._site is not None and len(ex.effector_path) == 80
    assert ex.coverage() == effector_coverage(ex.effector_path.array()) > 1
    assert ex.coverage_until(40) <= ex.coverage()
    np.testing.assert_array_equal(ex.optimizer.inverse_model.numpy(), np.repeat(np.eye(2), 3, axis=0))


def test_the_cli_explores_a_myosuite_arm_and_a_missing_myosuite_exits_2(tmp_path, monkeypatch, capsys):
    from pitorch.train.rl import main

    _myo_env()
    assert main(["--env", "myoElbowPose1D6MRandom-v0", "--steps", "120", "--logdir", str(tmp_path / "runs"),
                 "--no-progress", "--set", "eval_every=0", "--set", "prefill=100", "--set", "learning_starts=100",
                 "--set", "log_every=60"]) == 0
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["scalars"]["buffer/coverage"] > 0 and summary["config"]["episode_steps"] == 0
    monkeypatch.setitem(sys.modules, "myosuite", None)
    assert main(["--env", "myoArmReachRandom-v0", "--logdir", str(tmp_path / "none")]) == 2
    assert "pip install 'pitorch[myo]'" in capsys.readouterr().err
    assert not (tmp_path / "none").exists() or not any((tmp_path / "none").iterdir())
