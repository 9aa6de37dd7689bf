"""A procedural indoor world: rooms and corridors on a grid of 1 m cells, built from a seed.

Coordinates: world x, y in metres with cell (ix, iy) covering [ix, ix+1) × [iy, iy+1); arrays
are indexed `[iy, ix]`. Yaw is measured from +x, counter-clockwise. The outer ring of cells is
always wall, so every ray and every robot stays inside the grid.

Walls are coloured per face (−x, +x, −y, +y): a face takes the style of the region (room or
corridor) it faces, so each room's walls look like that room from inside it, and a few faces
carry posters (a contrasting panel) as landmarks. Generation runs once on the host in NumPy;
the result is a frozen pytree of arrays that the JAX renderer and robot read.
"""

from __future__ import annotations

import colorsys
import dataclasses
from collections import deque
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.errors import MWMError

# Face order of the per-face arrays; a ray stepping +x hits a wall's −x face, and so on.
FACE_NEG_X, FACE_POS_X, FACE_NEG_Y, FACE_POS_Y = 0, 1, 2, 3
# The free neighbour (diy, dix) that each face looks at.
_FACE_NEIGHBOUR = ((0, -1), (0, 1), (-1, 0), (1, 0))
# Pattern parameters per face: m(u, v) = cu·a(u) + cv·b(v) + cx·(a xor b) + cg·v + cbox·box(u, v),
# a(u) = [frac(u·fu) < ½], b(v) = [frac(v·fv) < ½]; colour = rgb + clip(m, 0, 1)·(rgb2 − rgb).
P_CU, P_CV, P_CX, P_CG, P_FU, P_FV, P_BOX = range(7)
N_PATTERN = 8


@dataclass(frozen=True)
class WorldConfig:
    """World geometry, look and light. Hashable, so it is static under `jit`."""

    size: int = 20  # grid cells per side (1 m each), outer ring is wall
    min_room: int = 3  # room interior side, cells
    max_room: int = 6
    max_rooms: int = 8
    room_attempts: int = 300
    extra_links: int = 1  # corridors beyond the spanning tree, so there are loops
    pillar_prob: float = 0.5  # chance that a room of side ≥ 4 gets a landmark pillar
    poster_prob: float = 0.12  # chance per visible wall face of a contrasting poster
    wall_height: float = 1.0  # metres
    camera_height: float = 0.5  # metres above the floor
    light_range: float = 5.0  # distance (m) at which direct light has fallen to half
    ambient: float = 0.3  # light fraction that does not fall off
    ceiling_rgb: tuple = (0.86, 0.86, 0.82)

    def __post_init__(self):
        if self.size < 8:
            raise MWMError(f"WorldConfig.size={self.size} is too small; use at least 8 cells")
        if not 1 <= self.min_room <= self.max_room <= self.size - 2:
            raise MWMError(
                f"WorldConfig room sides min_room={self.min_room}, max_room={self.max_room} must satisfy "
                f"1 <= min_room <= max_room <= size-2 ({self.size - 2})"
            )
        if not 0.0 < self.camera_height < self.wall_height:
            raise MWMError(
                f"WorldConfig.camera_height={self.camera_height} must lie strictly between 0 and "
                f"wall_height={self.wall_height}"
            )


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class World:
    """A built world. G = config.size.

    wall: (G, G) bool — True where the cell is solid.
    region: (G, G) int32 — region id of free cells (rooms first, then corridors), −1 for walls.
    wall_rgb, wall_rgb2: (G, G, 4, 3) float32 in [0, 1] — per-face base and pattern colour.
    wall_pattern: (G, G, 4, N_PATTERN) float32 — per-face pattern parameters (see P_*).
    floor_rgb: (G, G, 3) float32 — floor colour of each cell.
    n_rooms: () int32 — regions 0..n_rooms−1 are rooms, the rest corridors (an array, so
        worlds of one config share compiled renderers).
    config: WorldConfig (static).
    """

    wall: jax.Array
    region: jax.Array
    wall_rgb: jax.Array
    wall_rgb2: jax.Array
    wall_pattern: jax.Array
    floor_rgb: jax.Array
    n_rooms: jax.Array
    config: WorldConfig = field(metadata=dict(static=True))

    @property
    def size(self) -> int:
        return self.config.size


# ---------------------------------------------------------------------------- layout
def _rooms(rng: np.random.Generator, cfg: WorldConfig) -> list[tuple[int, int, int, int]]:
    """Non-overlapping room interiors (x0, y0, w, h) with at least one wall cell between any two."""
    G = cfg.size
    rooms: list[tuple[int, int, int, int]] = []
    for _ in range(cfg.room_attempts):
        if len(rooms) >= cfg.max_rooms:
            break
        w = int(rng.integers(cfg.min_room, min(cfg.max_room, G - 2) + 1))
        h = int(rng.integers(cfg.min_room, min(cfg.max_room, G - 2) + 1))
        x0 = int(rng.integers(1, G - 1 - w + 1))
        y0 = int(rng.integers(1, G - 1 - h + 1))
        clash = any(
            x0 - 1 < rx + rw and rx < x0 + w + 1 and y0 - 1 < ry + rh and ry < y0 + h + 1 for rx, ry, rw, rh in rooms
        )
        if not clash:
            rooms.append((x0, y0, w, h))
    return rooms


def _links(rng: np.random.Generator, centres: np.ndarray, extra: int) -> list[tuple[int, int]]:
    """A minimum spanning tree over room centres (Manhattan distance) plus `extra` random links."""
    n = len(centres)
    if n < 2:
        return []
    dist = np.abs(centres[:, None, :] - centres[None, :, :]).sum(-1)
    in_tree = [0]
    edges = []
    while len(in_tree) < n:
        out = [j for j in range(n) if j not in in_tree]
        sub = dist[np.ix_(in_tree, out)]
        a, b = np.unravel_index(np.argmin(sub), sub.shape)
        edges.append((in_tree[a], out[b]))
        in_tree.append(out[b])
    others = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in edges and (j, i) not in edges]
    for k in rng.permutation(len(others))[: min(extra, len(others))]:
        edges.append(others[int(k)])
    return edges


def _carve_corridor(rng, free, region, a, b, rid):
    """An L-shaped 1-cell corridor between cells a and b (x, y); new cells get region `rid`."""
    (ax, ay), (bx, by) = a, b
    if rng.random() < 0.5:
        path = [(x, ay) for x in _span(ax, bx)] + [(bx, y) for y in _span(ay, by)]
    else:
        path = [(ax, y) for y in _span(ay, by)] + [(x, by) for x in _span(ax, bx)]
    for x, y in path:
        if not free[y, x]:
            free[y, x] = True
            region[y, x] = rid


def _span(a: int, b: int) -> range:
    return range(a, b + 1) if b >= a else range(a, b - 1, -1)


def reachable(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells 4-connected to `start` (iy, ix) through free cells: (G, G) bool."""
    seen = np.zeros_like(free, dtype=bool)
    if not free[start]:
        return seen
    seen[start] = True
    q = deque([start])
    while q:
        y, x = q.popleft()
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            ny, nx = y + dy, x + dx
            if 0 <= ny < free.shape[0] and 0 <= nx < free.shape[1] and free[ny, nx] and not seen[ny, nx]:
                seen[ny, nx] = True
                q.append((ny, nx))
    return seen


# ---------------------------------------------------------------------------- look
def _hsv(h, s, v) -> np.ndarray:
    return np.asarray(colorsys.hsv_to_rgb(h % 1.0, s, v), np.float32)


def _region_styles(rng, n_regions: int, n_rooms: int):
    """Per region: base colour, pattern colour, pattern parameters, floor colour."""
    hues = (rng.random() + np.arange(n_regions) / max(n_regions, 1)) % 1.0
    hues = hues[rng.permutation(n_regions)]
    rgb = np.zeros((n_regions, 3), np.float32)
    rgb2 = np.zeros((n_regions, 3), np.float32)
    pat = np.zeros((n_regions, N_PATTERN), np.float32)
    floor = np.zeros((n_regions, 3), np.float32)
    floor_base = np.array([0.42, 0.38, 0.33], np.float32)
    for r in range(n_regions):
        corridor = r >= n_rooms
        sat = rng.uniform(0.15, 0.3) if corridor else rng.uniform(0.45, 0.8)
        val = rng.uniform(0.6, 0.8) if corridor else rng.uniform(0.65, 0.95)
        rgb[r] = _hsv(hues[r], sat, val)
        style = int(rng.integers(0, 5))
        p = np.zeros(N_PATTERN, np.float32)
        if style == 0:  # plain, slightly darker lower half
            p[P_CV], p[P_FV] = 1.0, 1.0
            rgb2[r] = rgb[r] * 0.85
        elif style == 1:  # vertical stripes
            p[P_CU], p[P_FU] = 1.0, float(rng.integers(2, 5))
            rgb2[r] = rgb[r] * 0.65
        elif style == 2:  # horizontal stripes
            p[P_CV], p[P_FV] = 1.0, float(rng.integers(3, 7))
            rgb2[r] = np.clip(rgb[r] * 0.6 + 0.25, 0, 1)
        elif style == 3:  # checks
            f = float(rng.integers(2, 4))
            p[P_CX], p[P_FU], p[P_FV] = 1.0, f, f
            rgb2[r] = rgb[r] * 0.6
        else:  # vertical gradient to a second hue
            p[P_CG] = 1.0
            rgb2[r] = _hsv(hues[r] + rng.uniform(0.1, 0.25), sat, val)
        pat[r] = p
        tint = _hsv(hues[r], 0.5, 0.6)
        floor[r] = floor_base * 0.7 + tint * 0.3 if not corridor else floor_base * 0.9
    return rgb, rgb2, pat, floor


def make_world(seed: int, config: WorldConfig = WorldConfig()) -> World:
    """Build the world for `seed`: same seed and config, same arrays (host NumPy, deterministic)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    cfg = config
    G = cfg.size
    free = np.zeros((G, G), bool)
    region = -np.ones((G, G), np.int32)
    rooms = _rooms(rng, cfg)
    if not rooms:
        raise MWMError(f"no room fits in a {G}x{G} grid with min_room={cfg.min_room}; raise size or lower min_room")
    for r, (x0, y0, w, h) in enumerate(rooms):
        free[y0 : y0 + h, x0 : x0 + w] = True
        region[y0 : y0 + h, x0 : x0 + w] = r
    n_rooms = len(rooms)
    centres = np.array([(x0 + w // 2, y0 + h // 2) for x0, y0, w, h in rooms])
    links = _links(rng, centres, cfg.extra_links)
    for k, (a, b) in enumerate(links):
        _carve_corridor(rng, free, region, tuple(centres[a]), tuple(centres[b]), n_rooms + k)

    # Landmark pillars strictly inside big rooms (a removed interior cell cannot disconnect a room).
    pillars: dict[tuple[int, int], np.ndarray] = {}
    for x0, y0, w, h in rooms:
        if w >= 4 and h >= 4 and rng.random() < cfg.pillar_prob:
            px = int(rng.integers(x0 + 1, x0 + w - 1))
            py = int(rng.integers(y0 + 1, y0 + h - 1))
            free[py, px] = False
            region[py, px] = -1
            pillars[(py, px)] = _hsv(rng.random(), 0.9, 0.95)

    # Keep the component of the first room (connected by construction; this makes it a guarantee).
    x0, y0, w, h = rooms[0]
    start = tuple(int(v) for v in np.argwhere(free[y0 : y0 + h, x0 : x0 + w])[0] + (y0, x0))
    comp = reachable(free, start)
    region[~comp] = -1
    free = comp
    n_regions = n_rooms + len(links)

    rgb, rgb2, pat, floor = _region_styles(rng, n_regions, n_rooms)
    wall_rgb = np.zeros((G, G, 4, 3), np.float32)
    wall_rgb2 = np.zeros((G, G, 4, 3), np.float32)
    wall_pat = np.zeros((G, G, 4, N_PATTERN), np.float32)
    for iy in range(G):
        for ix in range(G):
            if free[iy, ix]:
                continue
            for face, (dy, dx) in enumerate(_FACE_NEIGHBOUR):
                ny, nx = iy + dy, ix + dx
                if not (0 <= ny < G and 0 <= nx < G and free[ny, nx]):
                    continue
                r = region[ny, nx]
                jitter = np.float32(1.0 + 0.06 * rng.standard_normal())
                base = np.clip(rgb[r] * jitter, 0, 1)
                if (iy, ix) in pillars:  # pillars: saturated colour, vertical stripes, same on all faces
                    base = pillars[(iy, ix)]
                    wall_rgb[iy, ix, face], wall_rgb2[iy, ix, face] = base, base * 0.3
                    wall_pat[iy, ix, face, P_CU], wall_pat[iy, ix, face, P_FU] = 1.0, 2.0
                elif rng.random() < cfg.poster_prob:
                    wall_rgb[iy, ix, face] = base
                    wall_rgb2[iy, ix, face] = _hsv(rng.random(), rng.uniform(0.6, 1.0), rng.uniform(0.3, 1.0))
                    wall_pat[iy, ix, face, P_BOX] = 1.0
                else:
                    wall_rgb[iy, ix, face] = base
                    wall_rgb2[iy, ix, face] = np.clip(rgb2[r] * jitter, 0, 1)
                    wall_pat[iy, ix, face] = pat[r]
    floor_rgb = np.zeros((G, G, 3), np.float32)
    floor_rgb[free] = floor[region[free]]

    return World(
        wall=jnp.asarray(~free),
        region=jnp.asarray(region),
        wall_rgb=jnp.asarray(wall_rgb),
        wall_rgb2=jnp.asarray(wall_rgb2),
        wall_pattern=jnp.asarray(wall_pat),
        floor_rgb=jnp.asarray(floor_rgb),
        n_rooms=jnp.asarray(n_rooms, jnp.int32),
        config=cfg,
    )


def world_summary(world: World) -> dict:
    """Plain-Python description (for metadata files and logs)."""
    return {
        "config": dataclasses.asdict(world.config),
        "n_rooms": int(world.n_rooms),
        "n_regions": int(np.asarray(world.region).max()) + 1,
        "free_cells": int((~np.asarray(world.wall)).sum()),
    }


def ascii_map(world: World) -> str:
    """The grid as text, north (+y) up: '#' wall, a letter per region."""
    region = np.asarray(world.region)
    chars = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"
    rows = []
    for iy in range(region.shape[0] - 1, -1, -1):
        rows.append("".join("#" if r < 0 else chars[r % len(chars)] for r in region[iy]))
    return "\n".join(rows)
