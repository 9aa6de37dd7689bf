"""A planar disk robot in a `World`: NWM action convention, collisions, free-space sampling and
grid shortest paths.

Action convention (NWM's): action = (dx, dy, dyaw) with (dx, dy) the metric displacement in
the frame of the pose the step starts from (x forward, y left) and dyaw the yaw change, so

    new_xy = xy + R(yaw)·(dx, dy),   new_yaw = wrap(yaw + dyaw)

which is the inverse of the dataset's action maths (local waypoint = R(−yaw₀)·(p − p₀)).
The translation is swept in sub-steps no longer than `max_substep`; the robot stops at the
last free point (refined by bisection to ~1 mm) and the step reports a collision. Rotation
is always applied: a disk turning in place cannot hit anything.
"""

from __future__ import annotations

import functools
import heapq
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.errors import MWMError
from mwmjax.geometry import wrap_angle
from mwmjax.sim.world import World


@dataclass(frozen=True)
class RobotConfig:
    radius: float = 0.2  # m; must stay below 0.5 so only the 3×3 neighbouring cells matter
    max_substep: float = 0.05  # m between collision checks along a translation
    bisection_steps: int = 6  # refines the stop point to max_substep / 2**6

    def __post_init__(self):
        if not 0.0 < self.radius < 0.5:
            raise MWMError(f"RobotConfig.radius={self.radius} must be in (0, 0.5) m (grid cells are 1 m)")
        if not 0.0 < self.max_substep <= 2.0 * self.radius:
            raise MWMError(
                f"RobotConfig.max_substep={self.max_substep} must be in (0, 2*radius] so a wall corner cannot be skipped"
            )


@functools.partial(jax.jit, static_argnames=("radius",))
def is_free(world: World, xy: jax.Array, radius: float = RobotConfig.radius) -> jax.Array:
    """Whether a disk of `radius` at xy (..., 2) overlaps no wall cell (and is inside the grid): (...) bool."""
    G = world.size
    x, y = xy[..., 0], xy[..., 1]
    cx = jnp.floor(x).astype(jnp.int32)
    cy = jnp.floor(y).astype(jnp.int32)
    inside = (x >= 0) & (x < G) & (y >= 0) & (y < G)
    wall = world.wall.reshape(-1)
    blocked = ~inside
    r2 = radius * radius
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            nx, ny = cx + ox, cy + oy
            w = wall[jnp.clip(ny, 0, G - 1) * G + jnp.clip(nx, 0, G - 1)] | (nx < 0) | (nx >= G) | (ny < 0) | (ny >= G)
            ddx = jnp.maximum(jnp.maximum(nx - x, 0.0), x - (nx + 1))
            ddy = jnp.maximum(jnp.maximum(ny - y, 0.0), y - (ny + 1))
            blocked = blocked | (w & (ddx * ddx + ddy * ddy < r2))
    return ~blocked


def world_displacement(pose: jax.Array, action: jax.Array) -> jax.Array:
    """Robot-frame (dx, dy) of action (..., 3) at pose (..., 3) -> world-frame displacement (..., 2)."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    dx, dy = action[..., 0], action[..., 1]
    return jnp.stack([c * dx - s * dy, s * dx + c * dy], -1)


@functools.partial(jax.jit, static_argnames=("cfg",))
def step(world: World, pose: jax.Array, action: jax.Array, cfg: RobotConfig = RobotConfig()):
    """pose (3,), action (3,) = (dx, dy, dyaw) -> (new_pose (3,), collided () bool).

    Free motion lands exactly on xy + R(yaw)·(dx, dy). Vmap it for batches (`step_batch`).
    """
    pose = pose.astype(jnp.float32)
    action = action.astype(jnp.float32)
    xy = pose[:2]
    d = world_displacement(pose, action)
    length = jnp.sqrt(jnp.sum(d * d))
    n = jnp.maximum(jnp.ceil(length / cfg.max_substep), 1.0)
    free_at = lambda t: is_free(world, xy + t * d, cfg.radius)

    # March t = k/n, k = 1..n, until the first blocked point.
    def cond(st):
        k, blocked = st
        return (k <= n) & ~blocked

    def body(st):
        k, _ = st
        blocked = ~free_at(k / n)
        return jnp.where(blocked, k, k + 1.0), blocked

    k, blocked = jax.lax.while_loop(cond, body, (jnp.float32(1.0), jnp.bool_(False)))

    # Between the last free t_lo and the first blocked t_hi, bisect to the contact point.
    def bisect(_, st):
        lo, hi = st
        mid = 0.5 * (lo + hi)
        ok = free_at(mid)
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, cfg.bisection_steps, bisect, ((k - 1.0) / n, k / n))
    # Free motion: the exact commanded endpoint (not an accumulated sum of sub-steps).
    new_xy = jnp.where(blocked, xy + lo * d, xy + d)
    new_yaw = wrap_angle(pose[2] + action[2])
    return jnp.concatenate([new_xy, new_yaw[None]]), blocked


@functools.partial(jax.jit, static_argnames=("cfg",))
def step_batch(world: World, poses: jax.Array, actions: jax.Array, cfg: RobotConfig = RobotConfig()):
    """poses (B, 3), actions (B, 3) -> (new_poses (B, 3), collided (B,))."""
    return jax.vmap(lambda p, a: step(world, p, a, cfg))(poses, actions)


@functools.partial(jax.jit, static_argnames=("cfg",))
def rollout(world: World, pose: jax.Array, actions: jax.Array, cfg: RobotConfig = RobotConfig()):
    """Execute actions (T, 3) from pose (3,) -> (poses (T+1, 3) including the start, collided (T,))."""

    def body(p, a):
        q, c = step(world, p, a, cfg)
        return q, (q, c)

    _, (ps, cs) = jax.lax.scan(body, pose.astype(jnp.float32), actions)
    return jnp.concatenate([pose.astype(jnp.float32)[None], ps]), cs


@functools.partial(jax.jit, static_argnames=("cfg",))
def free_space_sample(world: World, key: jax.Array, cfg: RobotConfig = RobotConfig()) -> jax.Array:
    """A random collision-free pose (3,): a uniform free cell, a point at least `radius` from its
    borders (so it is free whatever the neighbours are), a uniform yaw. Vmap it over keys for batches."""
    G = world.size
    k1, k2, k3 = jax.random.split(key, 3)
    free = ~world.wall.reshape(-1)
    logits = jnp.where(free, 0.0, -jnp.inf)
    cell = jax.random.categorical(k1, logits)
    off = jax.random.uniform(k2, (2,), jnp.float32, cfg.radius, 1.0 - cfg.radius)
    yaw = jax.random.uniform(k3, (), jnp.float32, -jnp.pi, jnp.pi)
    xy = jnp.stack([(cell % G).astype(jnp.float32), (cell // G).astype(jnp.float32)]) + off
    return jnp.concatenate([xy, yaw[None]])


# ---------------------------------------------------------------------------- host-side grid search
_MOVES8 = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def cell_of(xy) -> tuple[int, int]:
    """(ix, iy) of a world point."""
    return int(np.floor(xy[0])), int(np.floor(xy[1]))


def bfs_distances(world: World, goal_cell: tuple[int, int]) -> np.ndarray:
    """Grid geodesic distance (m) from every cell to goal_cell (ix, iy); inf for walls/unreachable.

    8-connected without cutting corners (a diagonal move needs both side cells free), a Dijkstra
    with step costs 1 and √2 so distances are path lengths through cell centres.
    """
    wall = np.asarray(world.wall)
    G = wall.shape[0]
    gx, gy = goal_cell
    dist = np.full((G, G), np.inf)
    if not (0 <= gx < G and 0 <= gy < G) or wall[gy, gx]:
        raise MWMError(f"goal cell {goal_cell} is not a free cell of the world; sample it with free_space_sample")
    dist[gy, gx] = 0.0
    heap = [(0.0, gx, gy)]
    while heap:
        d, x, y = heapq.heappop(heap)
        if d > dist[y, x]:
            continue
        for mx, my in _MOVES8:
            nx, ny = x + mx, y + my
            if wall[ny, nx] or (mx and my and (wall[y, nx] or wall[ny, x])):
                continue  # the outer ring is wall, so neighbours never leave the grid
            nd = d + (1.4142135623730951 if mx and my else 1.0)
            if nd < dist[ny, nx]:
                dist[ny, nx] = nd
                heapq.heappush(heap, (nd, nx, ny))
    return dist


def shortest_path(world: World, start_xy, goal_xy) -> np.ndarray:
    """Cell-centre waypoints (K, 2) from the start's cell to the goal's cell (both included)."""
    s, g = cell_of(start_xy), cell_of(goal_xy)
    dist = bfs_distances(world, g)
    if not np.isfinite(dist[s[1], s[0]]):
        raise MWMError(f"no free path from cell {s} to cell {g}; both must be free cells of the world")
    wall = np.asarray(world.wall)
    path = [s]
    x, y = s
    while (x, y) != g:
        best = None
        for mx, my in _MOVES8:
            nx, ny = x + mx, y + my
            if wall[ny, nx] or (mx and my and (wall[y, nx] or wall[ny, x])):
                continue
            c = dist[ny, nx] + (1.4142135623730951 if mx and my else 1.0)
            if best is None or c < best[0] - 1e-9:
                best = (c, nx, ny)
        _, x, y = best
        path.append((x, y))
    return np.asarray(path, np.float64) + 0.5


def geodesic_distance(world: World, a_xy, b_xy) -> float:
    """Grid shortest-path length (m) between the cells of two points."""
    g = cell_of(b_xy)
    s = cell_of(a_xy)
    return float(bfs_distances(world, g)[s[1], s[0]])
