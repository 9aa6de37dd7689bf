"""A JAX ray caster for `World`: one DDA ray per image column, then per-row shading.

Camera model: a pinhole at height `camera_height` looking along yaw, horizontal field of view
`fov` (radians), square pixels, focal length f = (W/2)/tan(fov/2) pixels. The ray of column c
is d_c = forward + right·x_c/f with x_c the column's offset from the centre, so the DDA hit
distance along d_c is the distance along the view direction (no fish-eye) and the wall of
column c spans rows where 0 ≤ camera_height − y·dist_c/f ≤ wall_height (y = row offset,
positive downwards). Floor and ceiling rows are shaded at their plane distance
f·height/|y|. Light falls off as ambient + (1 − ambient)/(1 + (dist/light_range)²), and faces
crossed along y are darker than faces crossed along x, so corners read.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from mwmjax.sim.world import P_BOX, P_CG, P_CU, P_CV, P_CX, P_FU, P_FV, World, WorldConfig

Y_FACE_SHADE = 0.82  # brightness of faces crossed along y relative to those crossed along x
GRID_LINE = 0.04  # half-width (m) of the floor's cell-boundary lines
GRID_CONTRAST = 0.35


def light(cfg: WorldConfig, dist: jax.Array) -> jax.Array:
    """Light factor at distance `dist` (m, any shape)."""
    return cfg.ambient + (1.0 - cfg.ambient) / (1.0 + (dist / cfg.light_range) ** 2)


def focal_px(width: int, fov: float) -> float:
    return (width / 2.0) / math.tan(fov / 2.0)


def column_rays(pose: jax.Array, width: int, fov: float) -> jax.Array:
    """Per-column ray directions (forward component 1): pose (3,) -> (W, 2)."""
    f = focal_px(width, fov)
    xc = (jnp.arange(width, dtype=jnp.float32) + 0.5 - width / 2.0) / f
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    fwd = jnp.stack([c, s])
    right = jnp.stack([s, -c])
    return fwd[None, :] + xc[:, None] * right[None, :]


def cast(world: World, origin: jax.Array, rays: jax.Array):
    """DDA through the grid. origin (2,), rays (R, 2) -> (dist (R,), cell (R, 2) int32 [ix, iy],
    face (R,) int32, u (R,) in [0, 1) left-to-right along the face as seen by the ray)."""
    G = world.size
    wall = world.wall.reshape(-1)
    px, py = origin[0], origin[1]
    rx, ry = rays[:, 0], rays[:, 1]
    tiny = 1e-12
    dx = jnp.where(jnp.abs(rx) < tiny, 1e30, jnp.abs(1.0 / jnp.where(rx == 0, 1.0, rx)))
    dy = jnp.where(jnp.abs(ry) < tiny, 1e30, jnp.abs(1.0 / jnp.where(ry == 0, 1.0, ry)))
    sx = jnp.where(rx < 0, -1, 1).astype(jnp.int32)
    sy = jnp.where(ry < 0, -1, 1).astype(jnp.int32)
    mx0 = jnp.floor(px).astype(jnp.int32)
    my0 = jnp.floor(py).astype(jnp.int32)
    fx = px - mx0
    fy = py - my0
    sdx0 = jnp.where(rx < 0, fx, 1.0 - fx) * dx
    sdy0 = jnp.where(ry < 0, fy, 1.0 - fy) * dy
    R = rays.shape[0]
    mx0 = jnp.broadcast_to(mx0, (R,))
    my0 = jnp.broadcast_to(my0, (R,))

    def body(_, st):
        mx, my, sdx, sdy, side, done = st
        go_x = (sdx < sdy) & ~done
        go_y = ~(sdx < sdy) & ~done
        mx = mx + jnp.where(go_x, sx, 0)
        my = my + jnp.where(go_y, sy, 0)
        sdx = sdx + jnp.where(go_x, dx, 0.0)
        sdy = sdy + jnp.where(go_y, dy, 0.0)
        side = jnp.where(go_x, 0, jnp.where(go_y, 1, side))
        inside = (mx >= 0) & (mx < G) & (my >= 0) & (my < G)
        hit = wall[jnp.clip(my, 0, G - 1) * G + jnp.clip(mx, 0, G - 1)] | ~inside
        return mx, my, sdx, sdy, side, done | hit

    init = (mx0, my0, sdx0, sdy0, jnp.zeros((R,), jnp.int32), jnp.zeros((R,), bool))
    # Any ray from inside crosses at most 2G cell borders before the outer wall.
    mx, my, sdx, sdy, side, _ = jax.lax.fori_loop(0, 2 * G + 2, body, init)
    dist = jnp.where(side == 0, sdx - dx, sdy - dy)
    hx = px + dist * rx
    hy = py + dist * ry
    fy_hit = hy - jnp.floor(hy)
    fx_hit = hx - jnp.floor(hx)
    # face hit: stepping +x hits the −x face (0) and looks +x, whose right-hand side is −y.
    face = jnp.where(side == 0, jnp.where(sx > 0, 0, 1), jnp.where(sy > 0, 2, 3)).astype(jnp.int32)
    u = jnp.select([face == 0, face == 1, face == 2], [1.0 - fy_hit, fy_hit, fx_hit], 1.0 - fx_hit)
    cell = jnp.stack([jnp.clip(mx, 0, G - 1), jnp.clip(my, 0, G - 1)], -1)
    return dist, cell, face, u


def _square(t: jax.Array) -> jax.Array:
    """1 on the first half of every unit period, else 0."""
    return (t - jnp.floor(t) < 0.5).astype(jnp.float32)


def render_one(world: World, pose: jax.Array, height: int, width: int, fov: float) -> jax.Array:
    """pose (3,) = (x, y, yaw) -> image (H, W, 3) uint8."""
    cfg = world.config
    G = world.size
    f = focal_px(width, fov)
    pose = pose.astype(jnp.float32)
    rays = column_rays(pose, width, fov)  # (W, 2)
    dist, cell, face, u = cast(world, pose[:2], rays)
    dist = jnp.maximum(dist, 1e-4)

    # Per-column wall attributes.
    idx = (cell[:, 1] * G + cell[:, 0]) * 4 + face
    rgb1 = world.wall_rgb.reshape(-1, 3)[idx]  # (W, 3)
    rgb2 = world.wall_rgb2.reshape(-1, 3)[idx]
    pat = world.wall_pattern.reshape(-1, world.wall_pattern.shape[-1])[idx]  # (W, P)
    lit = light(cfg, dist) * jnp.where(face >= 2, Y_FACE_SHADE, 1.0)  # (W,)
    a_u = _square(u * pat[:, P_FU])
    box_u = (jnp.abs(u - 0.5) < 0.25).astype(jnp.float32)
    col_const = pat[:, P_CU] * a_u  # part of m that depends on the column only

    # Per-row geometry: y = row offset from the horizon (positive downwards).
    y = jnp.arange(height, dtype=jnp.float32) + 0.5 - height / 2.0  # (H,)
    z = cfg.camera_height - y[:, None] * (dist / f)[None, :]  # (H, W) height of the wall point
    is_wall = (z >= 0.0) & (z <= cfg.wall_height)
    v = z / cfg.wall_height
    b_v = _square(v * pat[None, :, P_FV])
    xor = a_u[None, :] + b_v - 2.0 * a_u[None, :] * b_v
    box_v = (jnp.abs(v - 0.55) < 0.22).astype(jnp.float32)
    m = (
        col_const[None, :]
        + pat[None, :, P_CV] * b_v
        + pat[None, :, P_CX] * xor
        + pat[None, :, P_CG] * v
        + (pat[:, P_BOX] * box_u)[None, :] * box_v
    )
    m = jnp.clip(m, 0.0, 1.0)[..., None]
    wall_col = (rgb1[None] + m * (rgb2 - rgb1)[None]) * lit[None, :, None]  # (H, W, 3)

    # Ceiling rows (above the horizon) and floor rows (below): plane distance per row, world
    # point per pixel; each half computes only its own plane.
    top = height // 2
    d_ceil = f * (cfg.wall_height - cfg.camera_height) / jnp.maximum(-y[:top], 1e-3)  # (top,)
    d_floor = f * cfg.camera_height / jnp.maximum(y[top:], 1e-3)  # (H - top,)

    def plane_point(d):
        X = pose[0] + d[:, None] * rays[None, :, 0]
        Y = pose[1] + d[:, None] * rays[None, :, 1]
        return X, Y, jnp.floor(X), jnp.floor(Y)

    X, Y, fX, fY = plane_point(d_ceil)
    parity = (fX + fY) - 2.0 * jnp.floor(0.5 * (fX + fY))
    ceil_col = jnp.asarray(cfg.ceiling_rgb, jnp.float32) * ((1.0 - 0.06 * parity) * light(cfg, d_ceil)[:, None])[..., None]

    X, Y, fX, fY = plane_point(d_floor)
    ix = jnp.clip(fX, 0, G - 1).astype(jnp.int32)
    iy = jnp.clip(fY, 0, G - 1).astype(jnp.int32)
    floor_base = world.floor_rgb.reshape(-1, 3)[iy * G + ix]  # (H - top, W, 3)
    fxp, fyp = X - fX, Y - fY
    edge = jnp.minimum(jnp.minimum(fxp, 1.0 - fxp), jnp.minimum(fyp, 1.0 - fyp))
    fade = jnp.clip(1.0 - d_floor / 8.0, 0.0, 1.0)[:, None]  # grid lines fade out with distance (aliasing)
    line = (edge < GRID_LINE).astype(jnp.float32) * fade
    floor_col = floor_base * ((1.0 - GRID_CONTRAST * line) * light(cfg, d_floor)[:, None])[..., None]
    plane_col = jnp.concatenate([ceil_col, floor_col], 0)  # (H, W, 3)

    img = jnp.where(is_wall[..., None], wall_col, plane_col)
    return jnp.clip(img * 255.0 + 0.5, 0.0, 255.0).astype(jnp.uint8)


@functools.partial(jax.jit, static_argnames=("height", "width", "fov"))
def render(world: World, poses: jax.Array, height: int = 64, width: int = 64, fov: float = math.radians(90.0)) -> jax.Array:
    """poses (B, 3) = (x, y, yaw) -> images (B, H, W, 3) uint8. `fov` is horizontal, radians."""
    return jax.vmap(lambda p: render_one(world, p, height, width, fov))(poses)


def render_poses(world: World, poses, hw: tuple[int, int], fov_deg: float, chunk: int = 128):
    """poses (..., 3) -> frames (..., H, W, 3) uint8 numpy, rendered in padded chunks of `chunk`
    poses (one compilation per image size and chunk, whatever the number of poses)."""
    import numpy as np

    flat = np.asarray(poses, np.float32).reshape(-1, 3)
    n = len(flat)
    out = np.zeros((n, hw[0], hw[1], 3), np.uint8)
    for a in range(0, n, chunk):
        part = flat[a : a + chunk]
        k = len(part)
        if k < chunk:
            part = np.concatenate([part, np.repeat(part[-1:], chunk - k, 0)])
        out[a : a + k] = np.asarray(render(world, jnp.asarray(part), hw[0], hw[1], math.radians(fov_deg)))[:k]
    return out.reshape(*np.shape(poses)[:-1], hw[0], hw[1], 3)
