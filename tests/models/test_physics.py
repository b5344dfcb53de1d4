"""models.bodies.physics: bodies advanced without gymnasium's step equal gymnasium's env.step bit for bit (with and
without resets, on any number of threads), episodes end as gymnasium ends them, and an unstable body is found."""

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")

import gymnasium  # noqa: E402

from pitorch.models import GymWorld  # noqa: E402
from pitorch.models.bodies.physics import Physics, never, termination, time_limit  # noqa: E402

F64 = torch.float64


def _motors(steps: int, batch: int, m: int, seed: int) -> torch.Tensor:
    """Motor values in [−1.2, 1.2] (some beyond the range, which the world clips), drawn ahead."""
    g = torch.Generator().manual_seed(seed)
    return 2.4 * torch.rand(steps, batch, m, dtype=F64, generator=g) - 1.2


def _reference(env_id: str, seed: int, motors: torch.Tensor, world: GymWorld, **kwargs):
    """gymnasium's own loop: ``env.step`` with the world's controls, ``env.reset`` when an episode ends; the
    (steps, nq) positions, (steps, nv) velocities and the steps where an episode ended."""
    env = gymnasium.make(env_id, **kwargs)
    env.reset(seed=seed)
    qpos, qvel, ends = [], [], []
    for t, a in enumerate(motors[:, 0]):
        _, _, terminated, truncated, _ = env.step(world.scale_action(a.numpy()))
        if terminated or truncated:
            env.reset()
            ends.append(t)
        qpos.append(env.unwrapped.data.qpos.copy())
        qvel.append(env.unwrapped.data.qvel.copy())
    env.close()
    return np.array(qpos), np.array(qvel), ends


def _pitorch(world: GymWorld, motors: torch.Tensor):
    body = world.mujoco_envs()[0]
    world.reset()
    qpos, qvel, ends = [], [], []
    for t, a in enumerate(motors):
        world.step(a)
        if world.done[0]:
            ends.append(t)
        qpos.append(body.data.qpos.copy())
        qvel.append(body.data.qvel.copy())
    return np.array(qpos), np.array(qvel), ends


CASES = {
    "swimmer, no resets": ("Swimmer-v5", {}),
    "swimmer, a time limit of 300 steps": ("Swimmer-v5", {"max_episode_steps": 300}),
    "hopper, health terminations on": ("Hopper-v5", {"terminate_when_unhealthy": True, "max_episode_steps": 10**9}),
    "halfcheetah, no resets": ("HalfCheetah-v5", {}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_one_body_equals_gymnasium_env_step(case):
    """1 000 steps of one body through :class:`Physics` against ``env.step`` with the same controls: the positions
    and velocities agree to 1e-12 (they are the same operations on the same MjData, so in fact exactly), and the
    episodes end at the same steps."""
    env_id, kwargs = CASES[case]
    world = GymWorld(env_id, batch=1, seed=5, env_kwargs=dict(kwargs))
    assert world.physics is not None
    motors = _motors(1000, 1, world.n_motors, seed=1)
    try:
        got = _pitorch(world, motors)
    finally:
        world.close()
    ref = _reference(env_id, 5, motors, world, **({"max_episode_steps": 2**62} | kwargs))
    np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-12)
    assert got[2] == ref[2]
    if "time limit" in case:
        assert ref[2] == [299, 599, 899]
    if "hopper" in case:
        assert ref[2], "the hopper with random torques falls and is reset"


def test_threads_give_the_numbers_of_one_thread():
    """Six swimmers on 1 and on 3 physics threads: the same sensors, bit for bit."""
    motors = _motors(200, 6, 2, seed=2)
    out = []
    for threads in (1, 3):
        world = GymWorld("Swimmer-v5", batch=6, seed=0, noise=0.05, generator=torch.Generator().manual_seed(0),
                         physics_threads=threads)
        assert world.physics.threads == threads
        world.reset()
        out.append(torch.stack([world.step(a) for a in motors]))
        world.close()
    assert torch.equal(out[0], out[1])


@pytest.mark.parametrize("env_id", ["Ant-v5", "HumanoidStandup-v5"])
def test_observation_sensors_equal_env_step_observations(env_id):
    """With the observation as sensors (these include the contact forces that ``mj_rnePostConstraint``
    computes; HumanoidStandup lies on the ground, in contact, when it is reset), the world's sensors are
    gymnasium's observations of the same steps, and after a time-limit reset gymnasium's reset observation
    (``AutoresetMode.SAME_STEP``)."""
    kw = {"max_episode_steps": 25} | ({"terminate_when_unhealthy": False} if env_id == "Ant-v5" else {})
    world = GymWorld(env_id, batch=1, seed=3, sensors="observation", env_kwargs={"max_episode_steps": 25})
    env = gymnasium.make(env_id, **kw)
    env.reset(seed=3)
    world.reset()
    try:
        for a in _motors(60, 1, world.n_motors, seed=4):
            obs, _, terminated, truncated, _ = env.step(world.scale_action(a[0].numpy()))
            if terminated or truncated:
                obs, _ = env.reset()
            s = world.step(a)
            assert bool(world.done[0]) == (terminated or truncated)
            np.testing.assert_array_equal(s[0].numpy(), obs)
    finally:
        world.close()
        env.close()


def test_termination_table():
    def unwrapped(env_id, **kw):
        env = gymnasium.make(env_id, **kw)
        return env, env.unwrapped

    for env_id, expected in (("Swimmer-v5", "never"), ("HalfCheetah-v5", "never"), ("Hopper-v5", "health"),
                             ("Ant-v5", "health"), ("InvertedPendulum-v5", None)):
        env, body = unwrapped(env_id)
        end = termination(body)
        assert (None if end is None else "never" if end is never else "health") == expected, env_id
        env.close()
    env, body = unwrapped("Swimmer-v5")
    body.render_mode = "human"                     # a body that renders in its step keeps gymnasium's step
    assert termination(body) is None
    env.close()

    from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv

    class MySwimmer(SwimmerEnv):                   # a subclass may step differently
        pass

    assert termination(MySwimmer()) is None
    env = gymnasium.make("Swimmer-v5", max_episode_steps=77)
    assert time_limit(env) == 77 and time_limit(env.unwrapped) is None
    env.close()


def test_a_body_of_unknown_termination_is_stepped_by_gymnasium():
    world = GymWorld("InvertedPendulum-v5", batch=2, seed=0, sensors="observation")
    try:
        assert world.physics is None
        world.reset()
        for a in _motors(50, 2, world.n_motors, seed=0):
            s = world.step(a)
        assert torch.isfinite(s).all()
    finally:
        world.close()


@pytest.mark.parametrize("early", [False, True], ids=["mid-episode", "first step after the reset"])
def test_an_unstable_body_is_found_and_only_it(early):
    """A body whose velocity MuJoCo finds bad (it warns and resets the body) gets NaN sensors in that step; the
    other bodies of the batch are untouched. Found both from its time and, in the first step after t = 0 where the
    time cannot tell, from MuJoCo's warning counters."""
    world = GymWorld("Swimmer-v5", batch=3, seed=0)
    try:
        world.reset()
        motors = _motors(21, 3, 2, seed=0)
        if not early:
            for a in motors[:20]:
                world.step(a)
        body = world.mujoco_envs()[1]
        body.data.qvel[:] = 1e11                   # beyond MuJoCo's mjWARN_BADQVEL threshold (1e10)
        s = world.step(motors[20])
        assert torch.isnan(s[1]).all() and torch.isfinite(s[[0, 2]]).all()
        assert world._dx[-1][1] == 0.0 and world._dx[-1][0] != 0.0   # no travel counted for the reset body
        body.data.qvel[:] = 1e11                   # again, right after MuJoCo's reset (time < one control step)
        s = world.step(motors[20])
        assert torch.isnan(s[1]).all() and torch.isfinite(s[[0, 2]]).all()
        s = world.step(motors[20])                 # MuJoCo has reset it: it is stable again
        assert torch.isfinite(s).all()
    finally:
        world.close()


def test_physics_rejects_nothing_it_cannot_step_and_clamps_threads():
    env = gymnasium.make("Swimmer-v5")
    env.reset(seed=0)
    p = Physics([env.unwrapped], threads=8)
    assert p.threads == 8 and len(p._chunks) == 1 and len(p) == 1   # no more threads than bodies
    assert not p.step(np.zeros((1, 2))).any()
    p.close()
    env.close()


def test_the_time_limit_counter_survives_a_checkpoint():
    """A body with a time limit of 20 steps, checkpointed at step 30 and resumed in a new world, is reset at steps
    39, 59 and 79 as the uninterrupted one is, with the same sensors: the step counter and the bodies' reset-noise
    generators are in the checkpoint."""
    motors = _motors(80, 1, 2, seed=7)
    kw = {"max_episode_steps": 20}
    whole = GymWorld("Swimmer-v5", seed=1, env_kwargs=kw)
    whole.reset()
    ref = [whole.step(a) for a in motors]
    first = GymWorld("Swimmer-v5", seed=1, env_kwargs=kw)
    first.reset()
    for a in motors[:30]:
        first.step(a)
    import io

    buf = io.BytesIO()
    torch.save(first.state_dict(), buf)            # as a checkpoint is: loadable with weights_only=True
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    second = GymWorld("Swimmer-v5", seed=1, env_kwargs=kw)
    second.load_state_dict(state)
    got, ends = [], []
    for t, a in enumerate(motors[30:], 30):
        got.append(second.step(a))
        if second.done[0]:
            ends.append(t)
    assert ends == [39, 59, 79]
    assert all(torch.equal(x, y) for x, y in zip(got, ref[30:], strict=True))
    for w in (whole, first, second):
        w.close()


def test_auto_threads_take_one_thread_per_32_bodies_up_to_the_cap():
    from pitorch.models.bodies.physics import BODIES_PER_THREAD, auto_threads, limit_threads

    assert BODIES_PER_THREAD == 32
    try:
        limit_threads(4)
        assert [auto_threads(n) for n in (1, 31, 32, 64, 100, 1000)] == [1, 1, 1, 2, 3, 4]
        limit_threads(1)
        assert auto_threads(1000) == 1
    finally:
        limit_threads(None)
    world = GymWorld("Swimmer-v5", batch=2)
    assert world.physics.requested == 0 and world.physics.threads == 1
    world.close()
    with pytest.raises(ValueError, match="physics_threads must be an integer >= 0, got -1"):
        GymWorld("Swimmer-v5", physics_threads=-1)


@pytest.mark.parametrize("threads", [1, 2])
def test_a_stack_of_worlds_equals_each_world_stepped_alone(threads):
    """Three members, one of them without noise and one with another noise rate (the stack's masked noise path),
    two bodies each: stepped as one BodyStack (one physics call), each member's sensors, measures and noise colour
    equal those of its world stepped alone, bit for bit."""
    from pitorch.models.bodies.stack import BodyStack

    def worlds():
        kinds = [(0.1, 0.1), (0.0, 0.1), (0.2, 0.5)]
        return [GymWorld("Swimmer-v5", batch=2, seed=10 * k, noise=sigma, noise_rate=rate,
                         generator=torch.Generator().manual_seed(k), physics_threads=threads)
                for k, (sigma, rate) in enumerate(kinds)]

    motors = _motors(150, 6, 2, seed=3).reshape(150, 3, 2, 2)
    stacked = BodyStack(worlds())
    states = [stacked.reset()]
    states += [stacked.step(a) for a in motors]
    alone = worlds()
    try:
        for k, w in enumerate(alone):
            mine = [w.reset()] + [w.step(a[k]) for a in motors]
            assert all(torch.equal(x[k], y) for x, y in zip(states, mine, strict=True)), k
            other = stacked.worlds[k]
            assert torch.equal(other.color, w.color)
            assert other.speed(50) == w.speed(50) and other.coverage() == w.coverage()
            np.testing.assert_array_equal(other.path(), w.path())
            assert other.joint_amplitude(50) == w.joint_amplitude(50) and other.upright() == w.upright()
    finally:
        stacked.close()
        for w in alone:
            w.close()


@pytest.mark.parametrize("ground", [(0,), (0, 1)])
def test_cell_counter_equals_coverage_of_the_whole_path(ground):
    """The incremental count equals METRA's count over the whole path at every log step, across a new history."""
    from pitorch.models.bodies.measures import CellCounter, Rows, coverage

    rng = np.random.default_rng(0)
    counter = CellCounter(ground)
    for _ in range(2):                              # a second history (a reset) starts the count again
        rows = Rows((3, 2))
        for t in range(400):
            rows.append(np.cumsum(rng.normal(0, 0.3, (t + 1, 3, 2)), 0)[-1] - 40.0 * (t % 7 == 0))
            if t % 37 == 0 or t == 399:
                assert counter.count(rows) == coverage(rows.array(), ground), t
    assert CellCounter(()).count(rows) == 0.0


def test_a_world_of_a_stack_stepped_alone_is_refused_with_a_reason():
    from pitorch.models.bodies.stack import BodyStack

    worlds = [GymWorld("Swimmer-v5", seed=k) for k in range(2)]
    stack = BodyStack(worlds)
    stack.reset()
    a = torch.zeros(2, 1, 2, dtype=F64)
    stack.step(a)
    worlds[1].step(a[1])                           # takes world 1 out of the stack
    with pytest.raises(ValueError, match="stepped or reset on its own; step and reset the stack"):
        stack.step(a)
    stack.close()


def test_a_world_moved_to_float32_keeps_stepping_its_own_arrays():
    """``Module.float()`` after some steps replaces the buffers: the world's stack adopts them again, so the noise
    colour the checkpoint saves is the one the steps update."""
    world = GymWorld("Swimmer-v5", seed=0, noise=0.1, generator=torch.Generator().manual_seed(0))
    world.reset()
    a = torch.zeros(1, 2, dtype=F64)
    for _ in range(3):
        world.step(a)
    world.float()
    before = world.color.clone()
    s = world.step(a.float())
    assert s.dtype == torch.float32 and world.color.dtype == torch.float32
    assert not torch.equal(world.color, before)
    assert torch.equal(world.state_dict()["color"], world.color)
    world.close()
