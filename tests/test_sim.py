"""The built-in world: generation, ray casting, robot motion and grid paths."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mwmjax.errors import MWMError
from mwmjax.sim.render import Y_FACE_SHADE, light, render, render_one
from mwmjax.sim.robot import (
    RobotConfig,
    bfs_distances,
    free_space_sample,
    is_free,
    rollout,
    shortest_path,
    step,
    step_batch,
    world_displacement,
)
from mwmjax.sim.world import WorldConfig, make_world, reachable

FOV = math.radians(90.0)


@pytest.fixture(scope="module")
def world():
    return make_world(0)


def _free_cells(world):
    return [(int(ix), int(iy)) for iy, ix in np.argwhere(~np.asarray(world.wall))]


def _wall_facing_cell(world, direction):
    """A free cell (ix, iy) whose neighbour in `direction` ((1, 0) = +x, (0, 1) = +y) is wall."""
    wall = np.asarray(world.wall)
    dx, dy = direction
    for ix, iy in _free_cells(world):
        if wall[iy + dy, ix + dx]:
            return ix, iy
    raise AssertionError("no wall-facing cell")


# ---------------------------------------------------------------------------- world
@pytest.mark.parametrize("seed,size", [(0, 20), (1, 16), (2, 24), (7, 20)])
def test_world_is_deterministic_closed_and_connected(seed, size):
    cfg = WorldConfig(size=size)
    a, b = make_world(seed, cfg), make_world(seed, cfg)
    for name in ("wall", "region", "wall_rgb", "wall_rgb2", "wall_pattern", "floor_rgb"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    wall = np.asarray(a.wall)
    assert wall.shape == (size, size)
    assert wall[0].all() and wall[-1].all() and wall[:, 0].all() and wall[:, -1].all()
    free = ~wall
    assert int(a.n_rooms) >= 2 and free.sum() >= 20
    start = tuple(np.argwhere(free)[0])
    np.testing.assert_array_equal(reachable(free, start), free)  # one connected free space
    region = np.asarray(a.region)
    assert (region[wall] == -1).all() and (region[free] >= 0).all()


def test_different_seeds_give_different_worlds():
    assert not np.array_equal(np.asarray(make_world(0).wall), np.asarray(make_world(1).wall))


def test_world_config_rejects_bad_values():
    with pytest.raises(MWMError, match="camera_height"):
        WorldConfig(camera_height=1.5)
    with pytest.raises(MWMError, match="size"):
        WorldConfig(size=4)


# ---------------------------------------------------------------------------- rendering
def _two_poses(w):
    cell = _free_cells(w)[0]
    return jnp.array([[cell[0] + 0.5, cell[1] + 0.5, 0.3], [cell[0] + 0.4, cell[1] + 0.6, -2.0]], jnp.float32)


def test_render_is_deterministic_and_batching_changes_nothing(world):
    poses = _two_poses(world)
    a = np.asarray(render(world, poses, 12, 16, FOV))
    b = np.asarray(render(world, poses, 12, 16, FOV))
    assert a.dtype == np.uint8 and a.shape == (2, 12, 16, 3)
    assert a.tobytes() == b.tobytes()
    one = jax.jit(render_one, static_argnums=(2, 3, 4))
    single = np.stack([np.asarray(one(world, p, 12, 16, FOV)) for p in poses])
    np.testing.assert_array_equal(a, single)


def test_render_jit_matches_eager_fast():
    """The default-suite variant of the slow test below: one pose, a 4×6 image, the smallest world."""
    w = make_world(3, WorldConfig(size=8, max_room=3))
    pose = _two_poses(w)[:1]
    a = np.asarray(render(w, pose, 4, 6, FOV))
    with jax.disable_jit():
        eager = np.asarray(render_one(w, pose[0], 4, 6, FOV))
    np.testing.assert_array_equal(a[0], eager)


@pytest.mark.slow
def test_render_jit_matches_eager():
    # Eager mode compiles every primitive separately: ~10 s, hence slow; the small world keeps the loop short.
    w = make_world(3, WorldConfig(size=12, max_room=4))
    poses = _two_poses(w)
    a = np.asarray(render(w, poses, 12, 16, FOV))
    with jax.disable_jit():
        eager = np.stack([np.asarray(render_one(w, p, 12, 16, FOV)) for p in poses])
    np.testing.assert_array_equal(a, eager)


def _segment_distance(px, a, b):
    """Distance of colours px (N, 3) to the segment [a, b]."""
    ab = b - a
    t = np.clip(((px - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(px - (a + t[:, None] * ab), axis=1)


@pytest.mark.parametrize("direction,face,yaw", [((1, 0), 0, 0.0), ((0, 1), 2, math.pi / 2)])
def test_close_wall_shows_that_wall_colour(world, direction, face, yaw):
    ix, iy = _wall_facing_cell(world, direction)
    # 0.5 m from the wall at the cell centre, looking straight at it: the wall fills the image height.
    pose = jnp.array([[ix + 0.5, iy + 0.5, yaw]], jnp.float32)
    img = np.asarray(render(world, pose, 32, 32, FOV))[0].astype(np.float64)
    wx, wy = ix + direction[0], iy + direction[1]
    lit = float(light(world.config, jnp.float32(0.5))) * (Y_FACE_SHADE if face >= 2 else 1.0)
    c1 = np.asarray(world.wall_rgb)[wy, wx, face] * lit * 255
    c2 = np.asarray(world.wall_rgb2)[wy, wx, face] * lit * 255
    centre = img[:, 12:20].reshape(-1, 3)  # columns whose rays hit that cell (|offset| < 0.25 m)
    assert _segment_distance(centre, c1, c2).max() <= 1.5  # uint8 rounding only
    whole = _segment_distance(img.reshape(-1, 3), c1, c2)
    assert (whole <= 1.5).mean() > 0.5  # mostly that wall


def test_view_changes_with_yaw_and_is_periodic(world):
    ix, iy = _free_cells(world)[len(_free_cells(world)) // 2]
    yaws = [0.0, 0.4, 0.4 + 2 * math.pi]
    poses = jnp.array([[ix + 0.5, iy + 0.5, y] for y in yaws], jnp.float32)
    imgs = np.asarray(render(world, poses, 32, 32, FOV)).astype(np.int32)
    assert np.abs(imgs[0] - imgs[1]).mean() > 5.0
    assert np.abs(imgs[1] - imgs[2]).mean() < 1.0  # same view up to float rounding of yaw


def test_rooms_look_different(world):
    region = np.asarray(world.region)
    means = []
    for r in range(int(world.n_rooms)):
        cells = np.argwhere(region == r)
        iy, ix = cells[len(cells) // 2]
        poses = jnp.array([[ix + 0.5, iy + 0.5, k * math.pi / 4] for k in range(8)], jnp.float32)
        imgs = np.asarray(render(world, poses, 32, 32, FOV)).astype(np.float64)
        means.append(imgs.reshape(-1, 3).mean(0))
    means = np.asarray(means)
    d = np.linalg.norm(means[:, None] - means[None], axis=-1)
    d[np.diag_indices(len(means))] = np.inf
    assert d.min() > 3.0, d


# ---------------------------------------------------------------------------- robot
def test_step_into_wall_stops_at_the_wall(world):
    ix, iy = _wall_facing_cell(world, (1, 0))
    r = RobotConfig().radius
    pose = jnp.array([ix + 0.5, iy + 0.5, 0.0], jnp.float32)
    new, hit = step(world, pose, jnp.array([1.0, 0.0, 0.25], jnp.float32))
    new = np.asarray(new)
    assert bool(hit)
    assert bool(is_free(world, jnp.asarray(new[:2]), r))
    assert ix + 1 - r - 2e-3 <= new[0] < ix + 1 - r  # in contact, not inside
    assert new[1] == pytest.approx(iy + 0.5, abs=1e-6)
    assert new[2] == pytest.approx(0.25, abs=1e-6)  # rotation is still applied


def test_free_motion_is_exact_in_the_world_frame(world):
    region = np.asarray(world.region)
    cells = np.argwhere(region == 0)
    iy, ix = cells[len(cells) // 2]
    pose = np.array([ix + 0.5, iy + 0.5, 2.2], np.float32)
    action = np.array([0.12, -0.07, 0.3], np.float32)
    new, hit = step(world, jnp.asarray(pose), jnp.asarray(action))
    c, s = math.cos(pose[2]), math.sin(pose[2])
    expect = pose[:2] + np.array([c * action[0] - s * action[1], s * action[0] + c * action[1]])
    assert not bool(hit)
    np.testing.assert_allclose(np.asarray(new[:2]), expect, atol=2e-6)
    assert float(new[2]) == pytest.approx(2.5, abs=1e-6)
    # and it inverts the dataset's action maths: local = R(-yaw0)·(p1 - p0)
    d = np.asarray(new[:2], np.float64) - pose[:2]
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    np.testing.assert_allclose(local, action[:2], atol=2e-6)


def test_step_wraps_yaw_and_batch_matches_single(world):
    keys = jax.random.split(jax.random.key(0), 6)
    poses = jax.vmap(lambda k: free_space_sample(world, k))(keys)
    actions = jnp.array([[0.3, 0.0, 3.0], [-0.5, 0.2, -3.0], [2.0, 1.0, 0.1], [0.0, 0.0, 0.0], [0.1, -0.4, 6.0], [1.5, 0.0, 0.0]])
    bp, bh = step_batch(world, poses, actions)
    for i in range(len(keys)):
        p, h = step(world, poses[i], actions[i])
        np.testing.assert_array_equal(np.asarray(p), np.asarray(bp[i]))
        assert bool(h) == bool(bh[i])
    assert (np.asarray(bp[:, 2]) >= -math.pi).all() and (np.asarray(bp[:, 2]) < math.pi).all()


def test_free_space_sample_is_free_and_keyed(world):
    keys = jax.random.split(jax.random.key(1), 256)
    poses = jax.vmap(lambda k: free_space_sample(world, k))(keys)
    assert bool(is_free(world, poses[:, :2]).all())
    again = jax.vmap(lambda k: free_space_sample(world, k))(keys)
    np.testing.assert_array_equal(np.asarray(poses), np.asarray(again))
    assert len({(int(x), int(y)) for x, y in np.asarray(poses[:, :2])}) > 20  # spread over the free cells


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(
        st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-math.pi, math.pi)), min_size=16, max_size=16
    ),
)
def test_any_action_sequence_keeps_the_robot_in_free_space(world, seed, actions):
    start = free_space_sample(world, jax.random.key(seed))
    acts = jnp.asarray(np.array(actions, np.float32))
    poses, hits = rollout(world, start, acts)
    poses = np.asarray(poses)
    assert bool(is_free(world, jnp.asarray(poses[:, :2])).all())
    # every step moves along its commanded segment (t·d, t in [0, 1]), exactly to its end when free
    d_cmd = np.asarray(world_displacement(jnp.asarray(poses[:-1]), acts), np.float64)
    d_got = poses[1:, :2].astype(np.float64) - poses[:-1, :2]
    t = np.einsum("ij,ij->i", d_got, d_cmd) / np.maximum(np.einsum("ij,ij->i", d_cmd, d_cmd), 1e-12)
    np.testing.assert_allclose(d_got, np.clip(t, 0.0, 1.0)[:, None] * d_cmd, atol=1e-5)
    free_moves = ~np.asarray(hits)
    np.testing.assert_allclose(d_got[free_moves], d_cmd[free_moves], atol=1e-5)


def test_robot_config_rejects_bad_radius():
    with pytest.raises(MWMError, match="radius"):
        RobotConfig(radius=0.6)


# ---------------------------------------------------------------------------- grid paths
def test_shortest_path_is_free_adjacent_and_optimal(world):
    cells = _free_cells(world)
    start, goal = cells[0], cells[-1]
    path = shortest_path(world, (start[0] + 0.5, start[1] + 0.5), (goal[0] + 0.5, goal[1] + 0.5))
    assert tuple(path[0]) == (start[0] + 0.5, start[1] + 0.5) and tuple(path[-1]) == (goal[0] + 0.5, goal[1] + 0.5)
    steps = np.abs(np.diff(path, axis=0))
    assert (steps.max(1) == 1).all()
    assert bool(is_free(world, jnp.asarray(path, jnp.float32)).all())
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    dist = bfs_distances(world, goal)
    assert length == pytest.approx(dist[start[1], start[0]])
    assert length >= np.hypot(goal[0] - start[0], goal[1] - start[1]) - 1e-9
    with pytest.raises(MWMError, match="not a free cell"):
        bfs_distances(world, (0, 0))
