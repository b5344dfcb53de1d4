"""The field's measures of reward-free behaviour on a body: coverage (METRA's distinct 1 m cells), upright, and the
root's freedom they are read over; checked on paths whose answers are known, and on gymnasium's bodies."""

import importlib.util

import numpy as np
import pytest
import torch

from pitorch.models.bodies.measures import Rows, coverage, upright, visited_cells

needs_mujoco = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                  reason="the optional extra mujoco is not installed")


def test_coverage_counts_distinct_cells_as_metra_does():
    """A root going from (0.2, 0.2) to (2.7, 0.2) and on to (2.7, -1.4) visits the cells (0,0) (1,0) (2,0) (2,-1)
    (2,-2): five in the plane; three along x alone; a second body standing still visits one."""
    leg1 = np.stack([np.linspace(0.2, 2.7, 50), np.full(50, 0.2)], 1)
    leg2 = np.stack([np.full(50, 2.7), np.linspace(0.2, -1.4, 50)], 1)
    moving = np.concatenate([leg1, leg2])
    still = np.full_like(moving, 0.5)
    path = np.stack([moving, still], 1)                  # (steps, B = 2, 2)
    assert coverage(path, (0, 1)) == (5 + 1) / 2
    assert coverage(path, (0,)) == (3 + 1) / 2
    assert coverage(path, ()) == 0.0
    cells = visited_cells(path, (0, 1))
    assert sorted(map(tuple, cells[0])) == [(0, 0), (1, 0), (2, -2), (2, -1), (2, 0)]
    # the independent count: a Python set of the floored pairs
    assert len(cells[0]) == len({(int(np.floor(x)), int(np.floor(y))) for x, y in moving})


def test_upright_is_the_fraction_of_steps_with_the_up_axis_above_the_horizontal():
    up = Rows((2,))
    for z in ([1.0, 1.0], [0.5, -0.2], [-0.9, -1.0], [0.1, -1.0]):
        up.append(z)
    assert upright(up) == pytest.approx((3 + 1) / 8)
    assert upright(Rows((1,))) == 0.0


@needs_mujoco
@pytest.mark.parametrize("env_id,ground,tilts", [
    ("Swimmer-v5", (0, 1), False),       # slides along x and y, a hinge about z
    ("HalfCheetah-v5", (0,), True),      # rootx, rootz slides and the rooty hinge: planar in x-z
    ("Hopper-v5", (0,), True),
    ("Ant-v5", (0, 1), True),            # a free joint
])
def test_root_freedom_is_read_from_the_root_joints(env_id, ground, tilts):
    from pitorch.models import GymWorld

    world = GymWorld(env_id, batch=1)
    try:
        assert world.root.ground == ground and world.root.tilts == tilts
    finally:
        world.close()


@needs_mujoco
def test_a_cheetah_turned_on_its_back_is_not_upright_and_its_cells_are_counted():
    """HalfCheetah put on its back (rooty = π) and moved to x = 3.5 m: the up-axis points down from then on, and
    the cells along x are the start's and 3's; the measures survive a checkpoint."""
    from pitorch.models import GymWorld

    world = GymWorld("HalfCheetah-v5", batch=1, seed=0)
    try:
        world.reset()
        a = torch.zeros(1, world.n_motors, dtype=torch.float64)
        for _ in range(10):
            world.step(a)
        body = world.mujoco_envs()[0]
        qpos, qvel = body.data.qpos.copy(), body.data.qvel.copy()
        qpos[0], qpos[1], qpos[2] = 3.5, 0.8, np.pi
        body.set_state(qpos, qvel)
        for _ in range(10):
            world.step(a)
        assert world.upright() == pytest.approx(11 / 21)   # the reset and 10 steps upright, 10 on its back
        assert world.coverage() == 2.0 and sorted(world.visited_cells()[0][:, 0]) == [0, 3]
        state = world.get_extra_state()
        world.set_extra_state(state)
        assert world.upright() == pytest.approx(11 / 21) and world.coverage() == 2.0
    finally:
        world.close()
