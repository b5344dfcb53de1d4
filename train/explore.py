"""Self-organized exploration for off-policy reinforcement learning (Stable-Baselines3's SAC and TD3).

A self-organizing rule (DEP, TiPI or Sox) drives the body's actuators from the body's own joint angles (a muscle
body's: its muscles' lengths, normalized by their running range as depRL does), read from the MuJoCo model as the
body experiments read them, for stretches of the agent's training; the agent learns from
the replay buffer, which holds whatever was executed. The schemes are those of DEP-RL (Schumacher, Häufle,
Büchler, Schmitt, Martius, ICLR 2023):

* ``prefill``: the rule alone acts for the first N steps (it fills the buffer);
* ``switch``: after that, at every step where the agent acts, with probability p the rule takes over for the
  next L steps: it acts for a fraction p L / (1 + p L) of the steps;
* both together (the paper's), the default.

The rule keeps learning at every step, whoever acted: DEP from the sensors and the executed action (its C comes
from the sensors' velocities alone), Sox from every executed transition (its time-loop error takes the action
that was sent, whoever sent it, and its step the controller's own response at the state), TiPI's and Sox's forward
models from every executed transition. TiPI's controller step assumes that its own actions were executed (its
window of sensors is the loop's own), so it steps only inside its own stretches, with its window restarted at the
start of each. Evaluation (``model.predict(obs, deterministic=True)``, SB3's ``EvalCallback``) never
goes through the exploration: the agent's own deterministic policy is evaluated.

Usage with your own SB3 model (``pip install 'pitorch[rl]'``)::

    from stable_baselines3 import SAC
    from pitorch.train.explore import Exploration, exploring

    model = exploring(SAC)("MlpPolicy", "HalfCheetah-v5", seed=1,
                           exploration=Exploration("dep", prefill=5000, probability=0.01, length=20))
    model.learn(20_000)
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pitorch.models import DEPController, LinearForwardModel, TanhController
from pitorch.models.bodies.joints import joint_sensors, root_freedom
from pitorch.models.bodies.measures import EFFECTOR_CELL, CellCounter, Rows, coverage, effector_coverage
from pitorch.models.bodies.muscles import DEFAULT_EFFECTORS, is_muscle_body, normalize_lengths
from pitorch.models.bodies.noise import colored_noise_step
from pitorch.models.bodies.sensing import dep_inverse_model, site_id
from pitorch.optim import DEP, Sox, TiPI
from pitorch.train.experiments.bodies import BodyConfig
from pitorch.train.experiments.muscles import MuscleConfig

RULES = ("dep", "tipi", "sox")
"""The rules that can explore."""


def _defaults(config) -> dict:
    """A body experiment's sensor noise and DEP's κ and θ, as the exploration's arguments."""
    return {"sensor_noise": config.sensor_noise, "kappa": config.dep_kappa, "time_dist": config.dep_time_dist}


TORQUE_DEFAULTS = _defaults(BodyConfig)
"""The body experiments' sensor noise, DEP's κ and θ on joint angles (``BodyConfig``: 0.1, 1, 8)."""
MUSCLE_DEFAULTS = _defaults(MuscleConfig)
"""The muscle experiments' (``MuscleConfig``: 0.01 on the normalized lengths, depRL's κ = 100 and θ = 5)."""


class Intervention:
    """When the rule acts: always in the first ``prefill`` steps; after them, at a step where the agent acts, with
    probability ``probability`` the rule takes the next ``length`` steps (DEP-RL's schemes). Called once per
    environment step with the step's index; draws from its own generator."""

    def __init__(self, prefill: int = 0, probability: float = 0.0, length: int = 1,
                 generator: np.random.Generator | None = None):
        if isinstance(prefill, bool) or not isinstance(prefill, int) or prefill < 0:
            raise ValueError(f"prefill must be an integer >= 0, got {prefill!r}")
        if not isinstance(probability, (int, float)) or not 0 <= probability <= 1:
            raise ValueError(f"probability must be in [0, 1], got {probability!r}")
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ValueError(f"length must be an integer >= 1, got {length!r}")
        self.prefill, self.probability, self.length = prefill, float(probability), length
        self.generator = generator if generator is not None else np.random.default_rng(0)
        self.left = 0          # steps of the current stretch still to come

    def __call__(self, t: int) -> bool:
        if t < self.prefill:
            return True
        if self.left > 0:
            self.left -= 1
            return True
        if self.probability > 0 and self.generator.random() < self.probability:
            self.left = self.length      # the next L steps are the rule's; this one is the agent's
        return False

    @property
    def rate(self) -> float:
        """The fraction of steps after the prefill where the rule acts, in the long run: p L / (1 + p L)."""
        pl = self.probability * self.length
        return pl / (1 + pl)


class Exploration:
    """A self-organizing rule as the exploration of an off-policy agent (see the module).

    Args:
        rule: ``"dep"``, ``"tipi"`` or ``"sox"``; ``None``: no rule, the agent always acts (the buffer's coverage
            is still measured: the baselines of ``python -m train.rl``).
        prefill: steps at the start where the rule alone acts (default 5 000).
        probability, length: the switch: after the prefill, the rule takes over for ``length`` steps with
            probability ``probability`` at each step of the agent's (defaults 0.01 and 20, DEP-RL's
            ``intervention_proba`` and ``intervention_length`` for torque bodies; 0 switches it off).
        sensor_noise, noise_rate: the coloured noise on the joint angles (strength 0.1, rate 0.1), as on the
            body experiments: it starts DEP, whose C is zero until the joints move.
        kappa, tau, time_dist, bias_rate: DEP's κ, τ, θ and bias rate (the bodies' defaults: 1, 20, 8, 2e-5).
            On a muscle body (every actuator a MuJoCo muscle) the sensors are the muscles' normalized lengths,
            DEP's inverse model is M = −1, and the arguments left at their defaults (``None`` for
            ``sensor_noise``, ``kappa`` and ``time_dist``) take the muscle experiments' (0.01, depRL's 100 and 5).
        effector: the MuJoCo site whose 2 cm cells the buffer's coverage counts on a body that does not travel
            (a fixed base: the arms); default :data:`models.bodies.muscles.DEFAULT_EFFECTORS` of the env id.
        lr, tipi_tau, model_lr, model_s0: TiPI's ε_C and τ, its forward model's SGD rate and fixed S (the bodies'
            defaults: 0.3, 2, 0.05, 0.05).
        sox_lr, sox_model_lr: Sox's ε_C and its forward model's rate (the bodies' defaults: 0.1 and 0.1; Sox
            descends the logarithmic time-loop error and learns LpzRobots' extended model, S included, as on the
            bodies).
        seed: the seed of the switch's and the noise's generators (default: the agent's seed, or 0).
    """

    def __init__(self, rule: str = "dep", *, prefill: int = 5000, probability: float = 0.01, length: int = 20,
                 sensor_noise: float | None = None, noise_rate: float = 0.1, kappa: float | None = None, tau: int = 20,
                 time_dist: int | None = None, bias_rate: float = 2e-5, lr: float = 0.3, tipi_tau: int = 2,
                 model_lr: float = 0.05, model_s0: float = 0.05, sox_lr: float = 0.1, sox_model_lr: float = 0.1,
                 effector: str | None = None, seed: int | None = None):
        # the arguments left to the body: the torque bodies' defaults now, the muscle bodies' at attach
        self._body_defaults = {k for k, v in (("sensor_noise", sensor_noise), ("kappa", kappa),
                                              ("time_dist", time_dist)) if v is None}
        sensor_noise = TORQUE_DEFAULTS["sensor_noise"] if sensor_noise is None else sensor_noise
        kappa = TORQUE_DEFAULTS["kappa"] if kappa is None else kappa
        time_dist = TORQUE_DEFAULTS["time_dist"] if time_dist is None else time_dist
        if rule is not None and rule not in RULES:
            raise ValueError(f"rule must be one of {', '.join(RULES)} or None, got {rule!r}")
        if rule is None:
            prefill, probability = 0, 0.0
        if not isinstance(sensor_noise, (int, float)) or not 0 <= sensor_noise < math.inf:
            raise ValueError(f"sensor_noise must be a finite number >= 0, got {sensor_noise!r}")
        if not isinstance(noise_rate, (int, float)) or not 0 < noise_rate <= 1:
            raise ValueError(f"noise_rate must be in (0, 1], got {noise_rate!r}")
        Intervention(prefill, probability, length)      # checks the schedule's arguments now
        self.rule, self.seed = rule, seed
        self.schedule_args = (prefill, probability, length)
        self.sensor_noise, self.noise_rate = float(sensor_noise), float(noise_rate)
        self.dep_args = {"kappa": kappa, "tau": tau, "time_dist": time_dist, "bias_rate": bias_rate}
        self.tipi_args = {"lr": lr, "tau": tipi_tau}
        self.model_lr, self.model_s0 = model_lr, model_s0
        self.sox_lr, self.sox_model_lr = sox_lr, sox_model_lr
        self.effector = effector
        self.attached = False

    # -- set-up, once the agent's environments exist -------------------------------------------------------
    def attach(self, vec_env, seed: int | None = None) -> None:
        """Find the MuJoCo bodies of ``vec_env`` (an SB3 ``VecEnv`` whose environments run in this process,
        such as ``DummyVecEnv``) and build the rule for them: one controller shared by the B bodies."""
        seed = self.seed if self.seed is not None else (seed if seed is not None else 0)
        if not hasattr(vec_env, "envs"):
            raise ValueError(f"the exploration reads the bodies' joints, so the agent's environments must run in "
                             f"this process (a DummyVecEnv); got {type(vec_env).__name__}")
        self.bodies = [e.unwrapped for e in vec_env.envs]
        if not all(hasattr(b, "model") and hasattr(b, "data") for b in self.bodies):
            raise ValueError("the exploration needs MuJoCo environments (gymnasium's MujocoEnv): "
                             f"{type(self.bodies[0]).__name__} has no MuJoCo model")
        self.root = root_freedom(self.bodies[0].model)
        self.muscles = is_muscle_body(self.bodies[0].model)
        if self.muscles:
            for name in self._body_defaults:
                value = MUSCLE_DEFAULTS[name]
                if name == "sensor_noise":
                    self.sensor_noise = value
                else:
                    self.dep_args[name] = value
        spec = getattr(vec_env.envs[0], "spec", None)
        effector = self.effector or DEFAULT_EFFECTORS.get(getattr(spec, "id", None))
        self._site = None
        if not self.root.ground and effector is not None:   # a fixed base: the coverage of its effector
            self._site = site_id(self.bodies[0].model, effector, type(self.bodies[0]).__name__)
        B = len(self.bodies)
        self.generator = torch.Generator().manual_seed(seed)
        self.schedule = Intervention(*self.schedule_args, generator=np.random.default_rng(seed))
        self.path, self.cells = Rows((B, 2)), CellCounter(self.root.ground)
        self.effector_path, self.effector_cells = Rows((B, 3)), CellCounter((0, 1, 2), EFFECTOR_CELL)
        self.last_sensors = self.last_action = None
        self.acting = False
        self.steps = self.rule_steps = 0
        self.attached = True
        if self.rule is None:
            return
        if self.muscles:                 # the muscles' lengths, each normalized by its running range (depRL)
            self.joints = None
            n = m = int(self.bodies[0].model.nu)
            self.length_low, self.length_high = np.full((B, n), np.inf), np.full((B, n), -np.inf)
        else:
            self.joints = joint_sensors(self.bodies[0].model, type(self.bodies[0]).__name__)
            n, m = len(self.joints.names), int(self.bodies[0].model.nu)
        self.noise = torch.zeros(B, n, dtype=torch.float64)
        # M = −1 for muscle lengths (an excited muscle shortens), the actuator-joint incidence for joint angles
        M = dep_inverse_model(self.joints, n, m, -1.0 if self.muscles else 1.0)
        if self.rule == "dep":           # DEP reads no forward model
            self.controller = DEPController(torch.zeros(m, n, dtype=torch.float64), kappa=self.dep_args["kappa"])
            self.optimizer = DEP([self.controller.C, self.controller.h], inverse_model=M, **self.dep_args)
        elif self.rule == "sox":         # the bodies' Sox: LpzRobots' extended model, the logarithmic error
            self.model = LinearForwardModel(n, m, estimator="lpz", lr=self.sox_model_lr, learn_world=True,
                                            S0=self.model_s0 * torch.eye(n, dtype=torch.float64), cause_aware=0.01,
                                            noise_rate=0.005)
            self.controller = TanhController(M.abs())
            self.optimizer = Sox([self.controller.C, self.controller.h], lr=self.sox_lr, model=self.model,
                                 log_error=True)
        else:
            self.model = LinearForwardModel(n, m, estimator="sgd", lr=self.model_lr,
                                            S0=self.model_s0 * torch.eye(n, dtype=torch.float64), learn_world=False)
            self.controller = TanhController(M.abs())
            self.optimizer = TiPI([self.controller.C, self.controller.h], model=self.model, **self.tipi_args)

    def new_episode(self) -> None:
        """The bodies were reset outside an episode's end (a new ``learn`` call): no transition is learned across
        it, and TiPI starts a new window."""
        self.last_sensors = self.last_action = None
        self.acting = False

    # -- what the bodies sense ----------------------------------------------------------------------------
    def sensors(self) -> torch.Tensor:
        """The joint angles of the B bodies scaled to [−1, 1] (a muscle body's normalized muscle lengths), with the
        coloured sensor noise: (B, n)."""
        if self.muscles:
            q = normalize_lengths(np.stack([b.data.actuator_length for b in self.bodies]), self.length_low,
                                  self.length_high)
        else:
            q = np.stack([self.joints.scale(b.data.qpos[self.joints.qpos]) for b in self.bodies])
        s = torch.from_numpy(q)
        if self.sensor_noise > 0:
            self.noise = colored_noise_step(self.noise, self.noise_rate, self.generator)
            s = s + self.sensor_noise * self.noise
        return s

    def root_position(self) -> np.ndarray:
        """(B, 2): the roots' x and y (the world position of body 1)."""
        return np.stack([np.asarray(b.data.xpos[1][:2], dtype=np.float64) for b in self.bodies])

    # -- one step -----------------------------------------------------------------------------------------
    def step(self, agent_action: np.ndarray, episode_starts: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """One environment step, before the environments are stepped: learn from the last transition, decide
        who acts, and return the scaled action to execute (B, m) in [−1, 1] with whether the rule chose it.
        ``agent_action`` is the agent's own scaled action; ``episode_starts`` marks bodies that were just reset
        (their last transition is not learned from)."""
        self.path.append(self.root_position())
        if self._site is not None:
            self.effector_path.append(np.stack([b.data.site_xpos[self._site] for b in self.bodies]))
        if self.rule is None:
            self.steps += 1
            return np.clip(np.asarray(agent_action, dtype=np.float64), -1.0, 1.0), False
        s = self.sensors()
        fresh = episode_starts is not None and bool(np.any(episode_starts))
        learnable = self.last_action is not None and not fresh
        if self.rule == "dep" and learnable:
            self.optimizer.step(s, self.last_action)          # DEP.step(x_t, y_{t-1}), whoever chose y_{t-1}
        act = self.schedule(self.steps)
        if act:
            with torch.no_grad():
                a = self.controller(s)
            if self.rule == "tipi":
                if not self.acting or fresh:
                    self.optimizer.reset_buffers()            # a new stretch of TiPI's own actions
                self.optimizer.step(s)                        # before the model learns (pimax.cpp's order)
            action = a.clamp(-1.0, 1.0).numpy()
            self.rule_steps += 1
        else:
            action = np.clip(np.asarray(agent_action, dtype=np.float64), -1.0, 1.0)
        if self.rule == "sox" and learnable:   # sox.cpp: Sox.step(x_{t-1}, y_{t-1}, x_t) after y_t, before the model
            self.optimizer.step(self.last_sensors, self.last_action, s)
        if self.rule in ("tipi", "sox") and learnable:
            self.model.learn(self.last_sensors, self.last_action, s)   # from every executed transition
        self.acting, self.steps = act, self.steps + 1
        self.last_sensors, self.last_action = s, torch.as_tensor(action, dtype=torch.float64)
        return action, act

    # -- what is measured -----------------------------------------------------------------------------------
    def coverage(self) -> float:
        """Distinct 1 m cells of the roots' x, y (x alone for a planar runner) visited so far, mean over bodies:
        the buffer's states, as METRA counts them; for a body with a fixed base, the distinct 2 cm cells of its
        effector (:func:`models.bodies.measures.effector_coverage`)."""
        if self._site is not None:
            return self.effector_cells.count(self.effector_path)
        return self.cells.count(self.path)

    def coverage_until(self, steps: int) -> float:
        """:meth:`coverage` of the buffer's first ``steps`` states."""
        if self._site is not None:
            return effector_coverage(self.effector_path.array()[:steps])
        return coverage(self.path.array()[:steps], self.root.ground)

    def acting_fraction(self) -> float:
        """The fraction of the steps so far where the rule acted."""
        return self.rule_steps / self.steps if self.steps else 0.0


class ExplorationMixin:
    """Put before an SB3 off-policy algorithm (``class ExploringSAC(ExplorationMixin, SAC)``, or
    :func:`exploring`): its ``_sample_action`` hands the action to :class:`Exploration`, which executes the
    rule's action where the rule acts, so that the replay buffer stores the executed action. Takes the keyword
    ``exploration`` (an :class:`Exploration`; default ``Exploration("dep")``)."""

    def __init__(self, *args, exploration: Exploration | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.exploration = exploration if exploration is not None else Exploration("dep")
        if self.env is not None:          # a model loaded without an env attaches at its first step
            self.exploration.attach(self.env, seed=self.seed)

    def _setup_learn(self, *args, **kwargs):
        before = self._last_obs
        out = super()._setup_learn(*args, **kwargs)
        if self._last_obs is not before and self.exploration.attached:   # SB3 reset the environments
            self.exploration.new_episode()
        return out

    def _excluded_save_params(self) -> list[str]:
        # the exploration holds the bodies' MuJoCo data, which does not pickle; a loaded model gets a fresh one
        return [*super()._excluded_save_params(), "exploration", "_exploration_resets"]

    def _sample_action(self, learning_starts, action_noise=None, n_envs=1):
        if not self.exploration.attached:
            self.exploration.attach(self.env, seed=self.seed)
        action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        scaled, by_rule = self.exploration.step(buffer_action, getattr(self, "_exploration_resets", None))
        if by_rule:
            buffer_action = scaled.astype(buffer_action.dtype)
            action = self.policy.unscale_action(buffer_action)
        self.logger.record("buffer/coverage", self.exploration.coverage())
        self.logger.record("explore/acting_fraction", self.exploration.acting_fraction())
        return action, buffer_action

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos):
        self._exploration_resets = np.asarray(dones, dtype=bool)     # these bodies start a new episode next
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)


def exploring(algorithm):
    """``algorithm`` (e.g. ``stable_baselines3.SAC`` or ``TD3``) with :class:`ExplorationMixin` in front."""
    return type(f"Exploring{algorithm.__name__}", (ExplorationMixin, algorithm), {})
