"""Rollouts of a world model, and the one path that rolls out and scores candidate action
sequences (`score_rollouts`, used by the CEM and by `rank`).

Rollout: predict the next latent from the context window, append it, drop the oldest frame,
repeat (`lax.scan` over steps, batched over rows). Time mode jumps from the true context straight
to each horizon with the summed per-frame deltas and rel_t = frames / 128 (docs/design.md §5).

Keys: every episode has its own key (one key is split into E), every rollout row has its own key
derived from its episode's, and every draw is `fold_in(row_key, step)`, so a candidate's prediction
does not depend on its chunk or its position in the batch, and permuting the episodes (with their
keys) permutes the plans.

The context window holds latents (the prediction is appended as a latent). NWM decodes, clips to
[−1, 1] and re-encodes with a VAE posterior draw; `context="pixel"` gives the decode-clip-re-encode
variant (posterior mean) (docs/differences.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mwmjax import diffusion as D
from mwmjax.data.actions import get_action
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.model import WorldModel

REL_T_SCALE = 128.0  # NWM's fixed relative-time divisor
CONTEXT_MODES = ("latent", "pixel")
GOAL_KINDS = ("image", "latent")


# ============================================================================ model helpers
def model_image_hw(wm: WorldModel) -> tuple[int, int]:
    """(H, W) of the images the model's tokenizer turns into its (input_size²) latents."""
    t = wm.tok_cfg
    f = t.vae.downsample_factor if t.kind == "vae" else t.pool * t.space_to_depth
    s = wm.cfg.input_size * f
    return s, s


def action_bounds(wm: WorldModel) -> tuple[tuple[float, float], tuple[float, float]]:
    return tuple(wm.spec.action_min), tuple(wm.spec.action_max)


def decode_frames(wm: WorldModel, latents) -> jax.Array:
    """(..., h, w, c) latents -> (..., H, W, 3) images clipped to [−1, 1] (as NWM's outputs)."""
    return jnp.clip(wm.decode(latents), -1.0, 1.0)


def _to_context(wm: WorldModel, z: jax.Array, context: str) -> jax.Array:
    if context == "pixel":
        return wm.encode(jnp.clip(wm.decode(z), -1.0, 1.0))
    return z


# ============================================================================ keys
def _is_key_batch(key, b: int) -> bool:
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key.ndim == 1
    return key.ndim == 2


def row_keys(key, b: int):
    """One key -> b row keys; b row keys pass through."""
    return key if _is_key_batch(key, b) else jax.random.split(key, b)


def episode_keys(key, e: int):
    """One key -> E episode keys (`jax.random.split`); E episode keys pass through."""
    keys = row_keys(key, e)
    if keys.shape[0] != e:
        raise MWMError(f"CEM: {keys.shape[0]} episode keys for {e} episodes (pass one key or one per episode)")
    return keys


def candidate_keys(episode_keys, repeats: int, n: int):
    """(E,) episode keys -> (E, R, N) rollout keys: split(fold_in(k_e, 1), R·N) in (repeat,
    candidate) order. A CEM iteration draws its rollouts' keys this way from its iteration keys, so
    `rank` with those keys reproduces the iteration's scores."""
    rows = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), repeats * n))(episode_keys)
    return rows.reshape((episode_keys.shape[0], repeats, n) + rows.shape[2:])


# ============================================================================ rollouts
def sample_rows(fn, sampler: SamplerConfig, keys, shape, schedule: D.Schedule | None = None) -> jax.Array:
    """Run `sampler` with denoiser fn(x_t, t) from per-row noise. keys (B,) -> x_0 (B, *shape).

    Draw 0 of row b is its x_T, draw 1 + j the noise of loop step j (the top step first)."""
    s = sampler.schedule() if schedule is None else schedule
    return D.sample(fn, s, D.row_normals(keys, 0, shape), kind=sampler.kind, eta=sampler.eta,
                    noise=D.row_noise(keys, shape) if sampler.noisy else None)


def _broadcast_rel_t(rel_t, b: int, t: int) -> jax.Array:
    r = jnp.asarray(rel_t, jnp.float32)
    if r.ndim == 0:
        return jnp.full((b, t), r)
    if r.ndim == 1:
        return jnp.broadcast_to(r[None], (b, t))
    return jnp.broadcast_to(r, (b, t))


def rollout(wm: WorldModel, ctx_latents, actions, rel_t, key, sampler: SamplerConfig = SamplerConfig(),
            *, context: str = "latent", return_all: bool = True, n_active=None) -> jax.Array:
    """Autoregressive prediction with a sliding context window.

    ctx_latents: (B, ctx, h, w, c) · actions: (B, T, 3) one model step each (for NWM's strided
    rollouts, sum the per-frame deltas first: `stride_actions`) · rel_t: scalar, (T,) or (B, T) ·
    key: one key or (B,) row keys · n_active: None or (B,) int — steps at or after n_active[b]
    leave row b unchanged (its terminal is then the prediction of step n_active[b] − 1).
    -> (B, T, h, w, c) predictions, or the terminal (B, h, w, c) when not `return_all`.
    """
    if context not in CONTEXT_MODES:
        raise MWMError(f"rollout context must be one of {CONTEXT_MODES}, got {context!r}")
    ctx_latents = jnp.asarray(ctx_latents, jnp.float32)
    actions = jnp.asarray(actions, jnp.float32)
    b, t = actions.shape[:2]
    if ctx_latents.shape[0] != b:
        raise MWMError(f"rollout: {ctx_latents.shape[0]} context rows but {b} action rows")
    if ctx_latents.shape[1] != wm.cfg.context_size:
        raise MWMError(f"rollout: the model takes {wm.cfg.context_size} context frames, got {ctx_latents.shape[1]}")
    keys = row_keys(key, b)
    rel = _broadcast_rel_t(rel_t, b, t)
    shape = ctx_latents.shape[2:]
    s = sampler.schedule()
    active = jnp.full((b,), t, jnp.int32) if n_active is None else jnp.asarray(n_active, jnp.int32)

    def step(carry, inp):
        ctx, last = carry
        j, y, r = inp
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, j))(keys)
        z = sample_rows(wm.denoiser(ctx, y, r), sampler, step_keys, shape, s)
        live = (j < active)[:, None, None, None]
        z = jnp.where(live, z, last)
        new_ctx = jnp.concatenate([ctx[:, 1:], _to_context(wm, z, context)[:, None]], axis=1)
        ctx = jnp.where(live[:, None], new_ctx, ctx)
        return (ctx, z), (z if return_all else None)

    init = (ctx_latents, ctx_latents[:, -1])
    xs = (jnp.arange(t), jnp.swapaxes(actions, 0, 1), jnp.swapaxes(rel, 0, 1))
    (_, last), zs = jax.lax.scan(step, init, xs)
    return jnp.swapaxes(zs, 0, 1) if return_all else last


def rollout_time(wm: WorldModel, ctx_latents, deltas, horizons: tuple[int, ...], key,
                 sampler: SamplerConfig = SamplerConfig()) -> jax.Array:
    """NWM's time mode: from the true context, one prediction per horizon h (frames) with action
    sum(deltas[:, :h]) and rel_t = h / 128. deltas: (B, T, 3) per-frame deltas; horizons: static
    frame counts in 1..T. -> (B, len(horizons), h, w, c)."""
    deltas = jnp.asarray(deltas, jnp.float32)
    b, t = deltas.shape[:2]
    bad = [h for h in horizons if not 1 <= h <= t]
    if bad:
        raise MWMError(f"time-mode horizons {bad} must lie in 1..{t} (the future frames given)")
    keys = row_keys(key, b)
    cum = jnp.cumsum(deltas, axis=1)
    hs = jnp.asarray(horizons, jnp.int32)
    shape = ctx_latents.shape[2:]
    s = sampler.schedule()

    def one(inp):
        j, h = inp
        y = cum[:, h - 1]
        r = jnp.full((b,), h / REL_T_SCALE, jnp.float32)
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, j))(keys)
        return sample_rows(wm.denoiser(ctx_latents, y, r), sampler, step_keys, shape, s)

    zs = jax.lax.map(one, (jnp.arange(len(horizons)), hs))
    return jnp.swapaxes(zs, 0, 1)


def stride_actions(deltas, stride: int) -> jax.Array:
    """(B, T, 3) per-frame deltas -> (B, T // stride, 3) sums over each stride (NWM's rollout at
    fps / stride); T must be a multiple of stride. Use rel_t = stride / 128 with them."""
    deltas = jnp.asarray(deltas)
    b, t = deltas.shape[:2]
    if stride < 1 or t % stride:
        raise MWMError(f"{t} future frames are not a whole number of strides of {stride}")
    return deltas.reshape(b, t // stride, stride, deltas.shape[-1]).sum(axis=2)


@functools.partial(jax.jit, static_argnames=("sampler", "context", "return_all"))
def rollout_jit(wm, ctx_latents, actions, rel_t, key, sampler: SamplerConfig = SamplerConfig(),
                context: str = "latent", return_all: bool = True):
    """`rollout`, compiled (one compilation per shape and sampler)."""
    return rollout(wm, ctx_latents, actions, rel_t, key, sampler, context=context, return_all=return_all)


@functools.partial(jax.jit, static_argnames=("horizons", "sampler"))
def rollout_time_jit(wm, ctx_latents, deltas, key, horizons: tuple[int, ...] = (), sampler: SamplerConfig = SamplerConfig()):
    """`rollout_time`, compiled (horizons and sampler are static)."""
    return rollout_time(wm, ctx_latents, deltas, horizons, key, sampler)


# ============================================================================ scoring candidates
def plan_path(deltas, n_steps=None, action_min=None, action_max=None) -> tuple[jax.Array, jax.Array]:
    """deltas (N, L, 3) -> (positions (N, L, 2) held after step n − 1, yaw (N,)) (`get_action`)."""
    kw = {} if action_min is None else {"action_min": action_min, "action_max": action_max}
    pos, yaw = get_action(deltas, **kw)
    if n_steps is None:
        return pos, yaw
    n = jnp.asarray(n_steps, jnp.int32)
    held = jnp.minimum(jnp.arange(deltas.shape[1])[None, :], n[:, None] - 1)
    return jnp.take_along_axis(pos, held[..., None], axis=1), yaw


def chunked_map(f, xs, chunk: int):
    """f over the leading axis of the pytree xs in chunks of `chunk` rows (`lax.map`), padding
    the last chunk by repeating row 0; f maps a batch to a pytree of batched outputs."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if chunk <= 0 or chunk >= n:
        return f(xs)
    m = -(-n // chunk)
    pad = m * chunk - n

    def split(a):
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
        return a.reshape((m, chunk) + a.shape[1:])

    out = jax.lax.map(f, jax.tree_util.tree_map(split, xs))
    return jax.tree_util.tree_map(lambda a: a.reshape((m * chunk,) + a.shape[2:])[:n], out)


def episode_inputs(ctx_latents, goal, goal_kind: str):
    """The checks and conversions every planning call starts with: -> (context latents
    (E, ctx, h, w, c) float32, goals as float32, leaves (E, ...))."""
    if goal_kind not in GOAL_KINDS:
        raise MWMError(f"goal_kind must be 'image' or 'latent', got {goal_kind!r}")
    ctx_latents = jnp.asarray(ctx_latents, jnp.float32)
    if ctx_latents.ndim != 5:
        raise MWMError(f"ctx_latents must be (E, ctx, h, w, c), got shape {ctx_latents.shape}")
    return ctx_latents, jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), goal)


def prepare_goals(wm: WorldModel, scorer, goal, goal_kind: str):
    """What the scorer compares against: `scorer.prepare` of the goals, goal latents
    (goal_kind "latent") decoded and clipped first."""
    return scorer.prepare(decode_frames(wm, goal) if goal_kind == "latent" else goal)


def score_rollouts(wm: WorldModel, ctx, goal_state, deltas, n_steps, keys, scorer, sampler: SamplerConfig, *,
                   context: str = "latent", chunk: int = 0, keep_latents: bool = False):
    """Roll out and score N candidate action sequences per episode, R times each: the one rollout
    and scoring path of the CEM and of `rank`.

    ctx (E, ctx, h, w, c) · goal_state: `scorer.prepare(goals)`, leaves (E, ...) · deltas
    (E, N, L, 3) normalised per-step actions · n_steps (E, N) active steps in 1..L · keys (E, R, N)
    one key per rollout. -> (raw scores (E, R, N), terminal latents (E, R, N, h, w, c) or None).
    Rows run `chunk` at a time (0: all at once) in (E, R, N) order.
    """
    e, n, lt = deltas.shape[:3]
    r = keys.shape[1]
    amin, amax = action_bounds(wm)
    pos, yaw = plan_path(deltas.reshape(e * n, lt, 3), n_steps.reshape(e * n), amin, amax)

    def rep(a):  # (E·N, ...) -> (E·R·N, ...), candidates repeated R times within their episode
        a = a.reshape((e, 1, n) + a.shape[1:])
        return jnp.broadcast_to(a, (e, r) + a.shape[2:]).reshape((e * r * n,) + a.shape[3:])

    def evaluate(batch):
        ep, d, p, y, k, m = batch
        term = rollout(wm, ctx[ep], d, 1.0 / REL_T_SCALE, k, sampler, context=context, return_all=False, n_active=m)
        img = decode_frames(wm, term) if scorer.needs_image else None
        g = jax.tree_util.tree_map(lambda a: a[ep], goal_state)
        score = jnp.asarray(scorer(term, img, p, y, g), jnp.float32)
        return (score, term) if keep_latents else (score,)

    ep = jnp.repeat(jnp.arange(e), r * n)
    rows = keys.reshape((e * r * n,) + keys.shape[3:])
    out = chunked_map(evaluate, (ep, rep(deltas.reshape(e * n, lt, 3)), rep(pos), rep(yaw), rows,
                                 rep(n_steps.reshape(e * n))), chunk)
    lat = out[1].reshape((e, r, n) + out[1].shape[1:]) if keep_latents else None
    return out[0].reshape(e, r, n), lat


def aggregate_repeats(raw, how: str):
    """(E, R, N) raw scores -> (E, N): the best ("best") or the mean ("mean") over repeats."""
    return jnp.max(raw, axis=1) if how == "best" else jnp.mean(raw, axis=1)
