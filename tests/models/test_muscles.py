"""Muscle bodies (MyoSuite) and the overactuated arm: the sensors against depRL's formula, the sign of DEP's inverse
model, the arm's MJCF against its one-actuator twin, and the measures against hand counts."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
import torch

from pitorch.models.bodies.measures import Rows, effector_coverage, joint_spread
from pitorch.models.bodies.muscles import normalize_lengths

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")


def _myosuite():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return pytest.importorskip("myosuite")


class DepRLMuscleStates:
    """A port of depRL's ``muscle_states`` (env_wrappers/wrappers.py), force_scale 0: the running range starts at
    (min, max) = (100, 0) and is updated only where no length is NaN."""

    def __init__(self):
        self.max_muscle = None

    def __call__(self, lce):
        if self.max_muscle is None:
            self.max_muscle = np.zeros_like(lce)
            self.min_muscle = np.ones_like(lce) * 100.0
        if not np.any(np.isnan(lce)):
            self.max_muscle = np.maximum(lce, self.max_muscle)
            self.min_muscle = np.minimum(lce, self.min_muscle)
        return (((lce - self.min_muscle) / (self.max_muscle - self.min_muscle + 0.1)) - 0.5) * 2.0


def test_normalize_lengths_is_depRL_formula_on_random_lengths():
    rng = np.random.default_rng(0)
    ports = [DepRLMuscleStates() for _ in range(3)]
    low, high = np.full((3, 5), np.inf), np.full((3, 5), -np.inf)
    for t in range(50):
        lengths = rng.uniform(0.05, 0.4, size=(3, 5))
        if t == 17:
            lengths[1, 2] = np.nan       # depRL skips the update of a body whose lengths hold a NaN
        ours = normalize_lengths(lengths, low, high)
        for b, port in enumerate(ports):
            np.testing.assert_allclose(ours[b], port(lengths[b]), rtol=0, atol=1e-15)
    assert np.all(ours[np.isfinite(ours)] < 1) and np.all(ours[np.isfinite(ours)] >= -1)


def test_muscle_world_senses_depRL_normalized_lengths_of_its_bodies():
    """Through the world that the loop steps: B = 2 arms, sensors without noise against depRL's formula applied to
    each body's own ``actuator_length`` after each step."""
    _myosuite()
    from pitorch.models import GymWorld

    world = GymWorld("myoElbowPose1D6MRandom-v0", batch=2, seed=3)
    assert world.muscles and world.n_sensors == world.n_motors == 6
    ports = [DepRLMuscleStates() for _ in range(2)]
    s = world.reset()
    bodies = world.mujoco_envs()
    for b in range(2):
        np.testing.assert_allclose(s[b].numpy(), ports[b](bodies[b].data.actuator_length.copy()), atol=1e-15)
    g = torch.Generator().manual_seed(0)
    for _ in range(30):
        s = world.step(2 * torch.rand(2, 6, dtype=torch.float64, generator=g) - 1)
        for b in range(2):
            np.testing.assert_allclose(s[b].numpy(), ports[b](bodies[b].data.actuator_length.copy()), atol=1e-15)
    assert float(s.max()) > -0.99           # the lengths moved off the first step's −1
    world.close()


def test_an_excited_muscle_shortens_so_DEP_inverse_model_is_minus_one():
    """Each of the elbow's 6 muscles, excited alone for 0.4 s from rest, is shorter than with no excitation:
    a motor value moves its own sensor the opposite way (M = −1), where a torque moves its joint's angle the same
    way (M = +1)."""
    _myosuite()
    from pitorch.models import GymWorld

    def lengths_after(excited: int | None) -> np.ndarray:
        world = GymWorld("myoElbowPose1D6MRandom-v0", batch=1, seed=0)
        world.reset()
        a = -torch.ones(1, 6, dtype=torch.float64)
        if excited is not None:
            a[0, excited] = 1.0
        for _ in range(20):
            world.step(a)
        out = world.mujoco_envs()[0].data.actuator_length.copy()
        world.close()
        return out

    rest = lengths_after(None)
    for i in range(6):
        assert lengths_after(i)[i] < rest[i] - 1e-4, f"muscle {i} did not shorten when excited"


def test_muscle_experiment_builds_DEP_with_minus_identity():
    """DEP's inverse model on a muscle body is M = -1 (the identity's negative), from the config's dep_inverse."""
    _myosuite()
    from pitorch.train.experiments import EXPERIMENTS

    exp = EXPERIMENTS["myohand"]       # the arm and the legs share its config class
    cfg = exp.config(steps=10, seed=1)
    setup = exp.build(cfg, {"rule": "dep"}, torch.Generator().manual_seed(1))
    M = setup.rule.settings["inverse_model"]
    assert torch.equal(M, -torch.eye(39, dtype=M.dtype))
    setup.world.close()


# ---- the overactuated arm ---------------------------------------------------------------------------------------

def _arm(k: int, **kwargs):
    import gymnasium as gym

    import pitorch.models.bodies.arm  # noqa: F401  (registers the arm)

    env = gym.make("pitorch/OveractuatedArm-v0", actuators_per_joint=k, **kwargs)
    env.reset(seed=0)
    return env


def test_overactuated_arm_xml_has_k_actuators_of_gear_one_over_k():
    from pitorch.models.bodies.arm import overactuated_arm_xml

    model = mujoco.MjModel.from_xml_string(overactuated_arm_xml(7, gear=2.0))
    assert model.nu == 14 and model.njnt == 2
    np.testing.assert_allclose(model.actuator_gear[:, 0], 2.0 / 7)
    assert list(model.actuator_trnid[:, 0]) == [0] * 7 + [1] * 7   # shoulder's, then elbow's
    with pytest.raises(ValueError, match="actuators_per_joint"):
        overactuated_arm_xml(0)


@pytest.mark.parametrize("k", [3, 100])
def test_k_actuators_of_gear_one_over_k_give_the_torque_of_one(k):
    """The same control on all k actuators of each joint: the same joint torques and the same motion as the arm with
    one actuator per joint, over 200 control steps (to rounding: the k torques are summed)."""
    one, many = _arm(1), _arm(k)
    rng = np.random.default_rng(1)
    for _ in range(200):
        u = rng.uniform(-1, 1, size=2)
        one.step(u)
        many.step(np.repeat(u, k))
        np.testing.assert_allclose(many.unwrapped.data.qfrc_actuator, one.unwrapped.data.qfrc_actuator,
                                   rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(many.unwrapped.data.qpos, one.unwrapped.data.qpos, rtol=1e-9, atol=1e-11)
    assert np.abs(one.unwrapped.data.qpos).max() > 0.1        # it moved


def test_overactuated_arm_is_stepped_by_pitorch_physics_as_by_env_step():
    from pitorch.models import GymWorld

    world = GymWorld("pitorch/OveractuatedArm-v0", batch=1, seed=2, env_kwargs={"actuators_per_joint": 4},
                     effector="hand")
    assert world.physics is not None and world.n_motors == 8 and world.n_sensors == 2
    assert world.joints.names == ["shoulder", "elbow"]
    np.testing.assert_array_equal(world.joints.incidence(), np.repeat(np.eye(2), 4, axis=0))
    ref = _arm(4)
    ref.reset(seed=2)
    world.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        a = 2 * torch.rand(1, 8, dtype=torch.float64, generator=g) - 1
        world.step(a)
        ref.step(a[0].numpy().astype(np.float32))
    np.testing.assert_array_equal(world.mujoco_envs()[0].data.qpos, ref.unwrapped.data.qpos)
    hand = ref.unwrapped.data.site_xpos[mujoco.mj_name2id(ref.unwrapped.model, mujoco.mjtObj.mjOBJ_SITE, "hand")]
    np.testing.assert_array_equal(world._effector.array()[-1, 0], hand)
    world.close()


def test_a_missing_myosuite_is_named_with_its_extra(monkeypatch):
    from pitorch.models import GymWorld
    from pitorch.models.bodies import MissingExtraError

    monkeypatch.setitem(sys.modules, "myosuite", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'pitorch\[myo\]'"):
        GymWorld("myoArmReachRandom-v0")


# ---- the measures against hand counts ------------------------------------------------------------------------

def test_effector_coverage_counts_distinct_2cm_cells_by_hand():
    # body 0 visits cells (0,0,0), (0,0,0), (1,0,0), (1,0,-1): 3 distinct; body 1 stays in one cell
    p = np.array([[[0.001, 0.001, 0.001], [0.505, 0.505, 0.505]],
                  [[0.019, 0.019, 0.019], [0.51, 0.51, 0.51]],
                  [[0.021, 0.0, 0.0], [0.505, 0.505, 0.519]],
                  [[0.039, 0.0, -0.001], [0.505, 0.505, 0.505]]])
    assert effector_coverage(p) == pytest.approx((3 + 1) / 2)
    assert effector_coverage(p, cell=1.0) == pytest.approx(1.5)   # body 0 crosses z = 0 into a second 1 m cell
    assert effector_coverage(np.zeros((0, 2, 3))) == 0.0


def test_the_incremental_effector_count_equals_the_whole_paths():
    """CellCounter over the three axes in 2 cm cells (what the world and the exploration log at every step) equals
    effector_coverage of the whole path at each count, with negative coordinates and across a new history."""
    from pitorch.models.bodies.measures import EFFECTOR_CELL, CellCounter

    rng = np.random.default_rng(1)
    counter = CellCounter((0, 1, 2), EFFECTOR_CELL)
    for _ in range(2):
        rows = Rows((2, 3))
        p = np.zeros((2, 3))
        for t in range(300):
            p = p + rng.normal(0, 0.015, (2, 3))
            rows.append(p - 0.5)
            if t % 23 == 0 or t == 299:
                assert counter.count(rows) == effector_coverage(rows.array()), t


def test_joint_spread_is_sd_over_range_of_the_last_window():
    rng = np.random.default_rng(0)
    low, high = np.array([-1.0, 0.0]), np.array([2.0, 0.5])
    q = rng.uniform(low, high, size=(400, 3, 2))                  # raw angles of 3 bodies, 2 joints
    rows = Rows((3, 2))
    for row in (q - (low + high) / 2) / ((high - low) / 2):        # the scaled angles the world records
        rows.append(row)
    by_hand = np.mean([[np.std(q[-100:, b, j]) / (high[j] - low[j]) for j in range(2)] for b in range(3)])
    assert joint_spread(rows, 100) == pytest.approx(by_hand, rel=1e-12)
    assert joint_spread(rows, 100) == pytest.approx(1 / np.sqrt(12), rel=0.15)   # uniform over the whole range


@pytest.mark.parametrize("name", ["myoarm", "myoleg", "myohand"])
def test_each_muscle_experiments_defaults_make_its_body(name):
    """Every muscle experiment's default body, sensors and effector site exist (the check a run makes before its
    run directory: a ConfigError, exit 2, otherwise)."""
    _myosuite()
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.experiments.bodies import preflight_body

    preflight_body(EXPERIMENTS[name].config())


def test_making_a_myosuite_body_silences_only_its_spec_warning(capsys):
    """quiet_making drops MyoSuite's 'empty prefix' warning (MuJoCo's and Python's), shows every other MuJoCo
    warning as MuJoCo would, and puts MuJoCo's handler back afterwards; other ids are left alone."""
    import warnings

    from pitorch.models.bodies.muscles import quiet_making

    before = mujoco.get_mju_user_warning()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with quiet_making("myoArmReachRandom-v0"):
            handler = mujoco.get_mju_user_warning()
            handler("Attaching a spec with an empty prefix may prevent the model from being saved correctly.")
            handler("Nan, Inf or huge value in QACC at DOF 3. The simulation is unstable.")
            warnings.warn("Attaching a spec with an empty prefix may prevent ...", UserWarning, stacklevel=1)
            warnings.warn("something else", UserWarning, stacklevel=1)
    out = capsys.readouterr().out
    assert "QACC at DOF 3" in out and "empty prefix" not in out
    assert [str(w.message) for w in caught] == ["something else"]
    assert mujoco.get_mju_user_warning() is before
    with quiet_making("Swimmer-v5"):
        assert mujoco.get_mju_user_warning() is before
