"""Rollouts of a world model, NWM's CEM planner and the ranking of given candidates, each one
compiled graph.

Rollout: predict the next latent from the context window, append it, drop the oldest frame,
repeat (`lax.scan` over steps, batched over rows). Time mode jumps from the true context straight
to each horizon with the summed per-frame deltas and rel_t = frames / 128 (docs/design.md §5).

CEM (NWM `planning_eval.py`): each candidate is a sample (normalised dx, dy, final-yaw fraction)
~ N(mu, std), turned into L per-step deltas by `mwmjax.data.actions.cem_deltas`, rolled out
`repeats` times with independent noise, scored (default: −LPIPS of the decoded, clipped terminal
frame to the goal image; "best" or "mean" over repeats), and the top-k refit mu and std. The whole
plan for a batch of episodes — iterations × samples × repeats × rollout steps × denoising steps —
is one jitted function; `CEMConfig.chunk` bounds how many candidates run through the model at
once (`lax.map` over chunks).

Ranking (`rank`): given candidate action sequences (E episodes × N candidates × L steps, e.g. a
policy's proposals) are rolled out and scored by the same function as the CEM's candidates
(`score_rollouts`), giving per-candidate scores and the best.

Keys: every episode has its own key (one key is split into E), every rollout row has its own key
derived from its episode's, and every draw is `fold_in(row_key, step)`, so a candidate's prediction
does not depend on its chunk or its position in the batch, and permuting the episodes (with their
keys) permutes the plans.

Differences from NWM, on purpose (docs/differences.md):
- the context window holds latents (the prediction is appended as a latent). NWM decodes, clips
  to [−1, 1] and re-encodes with a VAE posterior draw; `context="pixel"` gives the decode-clip-
  re-encode variant (posterior mean).
- NWM refits its third coordinate to the elites' last-step yaw delta (sample·π, radians) while it
  samples that coordinate as a fraction of π, and applies mu·π again to the final plan (so the
  final yaw term is π²·mean). `refit="samples"` (default) refits to the samples themselves;
  `refit="nwm"` reproduces NWM exactly.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mwmjax import diffusion as D
from mwmjax import lpips as L
from mwmjax.data.actions import cem_deltas, get_action
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.model import WorldModel

REL_T_SCALE = 128.0  # NWM's fixed relative-time divisor
CONTEXT_MODES = ("latent", "pixel")

# Incremented each time the CEM core is traced (a compilation); tests read it.
TRACE_COUNT = {"cem": 0, "rollout": 0, "rank": 0}


# ============================================================================ model helpers
def model_image_hw(wm: WorldModel) -> tuple[int, int]:
    """(H, W) of the images the model's tokenizer turns into its (input_size²) latents."""
    t = wm.tok_cfg
    f = t.vae.downsample_factor if t.kind == "vae" else t.pool * t.space_to_depth
    s = wm.cfg.input_size * f
    return s, s


def action_bounds(wm: WorldModel) -> tuple[tuple[float, float], tuple[float, float]]:
    return tuple(wm.spec.action_min), tuple(wm.spec.action_max)


def _is_key_batch(key, b: int) -> bool:
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key.ndim == 1
    return key.ndim == 2


def row_keys(key, b: int):
    """One key -> b row keys; b row keys pass through."""
    return key if _is_key_batch(key, b) else jax.random.split(key, b)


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


def _to_context(wm: WorldModel, z: jax.Array, context: str) -> jax.Array:
    if context == "pixel":
        return wm.encode(jnp.clip(wm.decode(z), -1.0, 1.0))
    return z


# ============================================================================ rollouts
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
    TRACE_COUNT["rollout"] += 1
    return rollout(wm, ctx_latents, actions, rel_t, key, sampler, context=context, return_all=return_all)


@functools.partial(jax.jit, static_argnames=("horizons", "sampler"))
def rollout_time_jit(wm, ctx_latents, deltas, key, horizons: tuple[int, ...] = (), sampler: SamplerConfig = SamplerConfig()):
    """`rollout_time`, compiled (horizons and sampler are static)."""
    return rollout_time(wm, ctx_latents, deltas, horizons, key, sampler)


def decode_frames(wm: WorldModel, latents) -> jax.Array:
    """(..., h, w, c) latents -> (..., H, W, 3) images clipped to [−1, 1] (as NWM's outputs)."""
    return jnp.clip(wm.decode(latents), -1.0, 1.0)


# ============================================================================ scorers
# A scorer maps a batch of N candidates to N scores (higher is better):
#   scorer(terminal_latents (N, h, w, c), images (N, H, W, 3) in [−1, 1] or None,
#          positions (N, L, 2), yaw (N,), goal (N, ...)) -> (N,)
# `needs_image` says whether it wants the decoded terminal frames; `label` names the score in
# figures (what a candidate's number is); `prepare(goal)` maps the
# per-episode goals (E, ...) once to what the scorer compares against (goal features).
# Scorers are registered dataclass pytrees (arrays as leaves, settings static), so they are
# arguments of the compiled planner.
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LPIPSScorer:
    """−LPIPS(terminal frame, goal image); goals are (E, H, W, 3) images in [−1, 1]."""

    params: Any
    cfg: L.LPIPSConfig = dataclasses.field(default=L.LPIPSConfig(), metadata=dict(static=True))
    needs_image = True
    label = "−LPIPS to goal"

    def prepare(self, goal):
        return L.features(self.params, self.cfg, jnp.clip(goal, -1.0, 1.0))

    def __call__(self, latents, images, positions, yaw, goal_feats):
        return -L.distance(self.params, L.features(self.params, self.cfg, images), goal_feats)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseScorer:
    """Model-free: −(‖final position − goal xy‖ + yaw_weight·|wrap(final yaw − goal yaw)|), goals
    (E, 3) (x, y in spacing units, yaw) in the start frame, or (E, 2) positions (yaw ignored)."""

    yaw_weight: float = dataclasses.field(default=0.0, metadata=dict(static=True))
    needs_image = False
    label = "−distance to goal pose"

    def prepare(self, goal):
        return jnp.asarray(goal, jnp.float32)

    def __call__(self, latents, images, positions, yaw, goal):
        d = jnp.linalg.norm(positions[:, -1] - goal[:, :2], axis=-1)
        if goal.shape[-1] > 2 and self.yaw_weight:
            e = yaw - goal[:, 2]
            d = d + self.yaw_weight * jnp.abs(jnp.arctan2(jnp.sin(e), jnp.cos(e)))
        return -d


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PixelScorer:
    """−mean |terminal frame − goal image| over pixels: a model-free image baseline, much
    cheaper than LPIPS (and what the tests plan with). Goals (E, H, W, 3) in [−1, 1]."""

    needs_image = True
    label = "−mean |pixel difference| to goal"

    def prepare(self, goal):
        return jnp.clip(goal, -1.0, 1.0)

    def __call__(self, latents, images, positions, yaw, goal):
        return -jnp.mean(jnp.abs(images - goal), axis=(1, 2, 3))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FunctionScorer:
    """A plain function `fn(latents, images, positions, yaw, goal) -> (N,)` as a scorer (the
    function is static: pass arrays it needs through `goal`)."""

    fn: Callable = dataclasses.field(metadata=dict(static=True))
    needs_image: bool = dataclasses.field(default=True, metadata=dict(static=True))

    @property
    def label(self) -> str:
        return getattr(self.fn, "label", None) or f"score of {getattr(self.fn, '__name__', 'the function')}"

    def prepare(self, goal):
        return goal

    def __call__(self, *args):
        return self.fn(*args)


def as_scorer(scorer):
    """A scorer object, or a plain callable wrapped in FunctionScorer."""
    if hasattr(scorer, "prepare") and hasattr(scorer, "needs_image"):
        return scorer
    if callable(scorer):
        return FunctionScorer(scorer, bool(getattr(scorer, "needs_image", True)))
    raise MWMError(f"scorer must be a callable or a scorer object, got {type(scorer).__name__}")


def default_scorer(lpips_params=None, lpips_cfg: L.LPIPSConfig | None = None) -> LPIPSScorer:
    """−LPIPS (AlexNet) with the given weights, else the pretrained ones from the user cache
    (read once per file version: `cem_plan(..., scorer=None)` in a loop does not reload them)."""
    if lpips_params is None:
        from mwmjax.cache import lpips_weights_path

        net = L.canonical_net(lpips_cfg.net if lpips_cfg else "alex")
        path = lpips_weights_path(net)
        if not path.exists():
            L.load_lpips(net)  # raises the error that says how to fetch them
        lpips_params, lpips_cfg = _cached_lpips(net, str(path), path.stat().st_mtime_ns)
    return LPIPSScorer(lpips_params, lpips_cfg or L.LPIPSConfig())


@functools.lru_cache(maxsize=4)
def _cached_lpips(net: str, path: str, mtime_ns: int):
    return L.load_lpips(net, path)


# ============================================================================ CEM
@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """NWM's CEM. Paper settings: benchmark (Table III) 120 samples, 1 iteration, 3 repeats,
    "best"; robot 3 iterations, 1 repeat. Hashable (a static argument of the compiled planner).

    mu, scale: initial mean and std of (dx, dy, final-yaw fraction); None: the dataset's
    cem_mu / cem_var_scale (datasets.yaml). refit: "samples" (refit to the elite samples) or
    "nwm" (NWM's last-step-delta refit). select: the returned plan is the refit mean ("mean",
    NWM) or the best candidate of the last iteration ("best"). chunk: candidates per model call
    (0: all at once). context: "latent" or "pixel" (see the module doc). final_rollout: roll out
    the returned plan once more for its predicted terminal frame and score. keep_latents: also
    return every candidate's terminal latent of the last iteration (E, R, S, h, w, c)."""

    num_samples: int = 120
    topk: int = 5
    iterations: int = 1
    repeats: int = 3
    aggregate: str = "best"
    len_traj: int = 8
    sampler: SamplerConfig = SamplerConfig("ddim", 5)
    mu: tuple[float, float, float] | None = None
    scale: tuple[float, float, float] | None = None
    refit: str = "samples"
    select: str = "mean"
    chunk: int = 0
    context: str = "latent"
    final_rollout: bool = True
    keep_latents: bool = False

    def __post_init__(self):
        if self.num_samples < 2 or self.iterations < 1 or self.repeats < 1 or self.len_traj < 1:
            raise MWMError("CEM needs num_samples >= 2 and iterations, repeats, len_traj >= 1; got "
                           f"{self.num_samples}, {self.iterations}, {self.repeats}, {self.len_traj}")
        if not 2 <= self.topk <= self.num_samples:
            raise MWMError(f"CEM topk must be in [2, num_samples={self.num_samples}] (the refit takes a std), got {self.topk}")
        if self.aggregate not in ("best", "mean"):
            raise MWMError(f"CEM aggregate must be 'best' or 'mean', got {self.aggregate!r}")
        if self.refit not in ("samples", "nwm"):
            raise MWMError(f"CEM refit must be 'samples' or 'nwm', got {self.refit!r}")
        if self.select not in ("mean", "best"):
            raise MWMError(f"CEM select must be 'mean' or 'best', got {self.select!r}")
        if self.context not in CONTEXT_MODES:
            raise MWMError(f"CEM context must be one of {CONTEXT_MODES}, got {self.context!r}")
        if self.chunk < 0:
            raise MWMError(f"CEM chunk must be >= 0, got {self.chunk}")
        for k in ("mu", "scale"):
            v = getattr(self, k)
            if v is not None and len(v) != 3:
                raise MWMError(f"CEM {k} must have 3 entries (dx, dy, final yaw), got {v}")

    @property
    def candidates(self) -> int:
        return self.num_samples * self.repeats


# The paper's two settings: the defaults are the benchmark's (Table III); on the robot CEM runs
# 3 iterations of single rollouts, averaged.
ROBOT_CEM = CEMConfig(iterations=3, repeats=1, aggregate="mean")


class CEMResult(NamedTuple):
    """Per episode e (E rows). Positions are NWM's: cumulative unnormalised steps in the start
    frame, in the dataset's spacing units; yaw is the summed yaw delta (radians)."""

    deltas: jax.Array  # (E, L, 3) the plan: normalised per-step deltas (steps >= n are 0)
    positions: jax.Array  # (E, L, 2) its waypoints (held after step n)
    yaw: jax.Array  # (E,) its final yaw
    mu: jax.Array  # (E, 3) the refit mean
    std: jax.Array  # (E, 3) the refit std
    score: jax.Array  # (E,) score of the final rollout of the plan (nan without final_rollout)
    terminal: jax.Array  # (E, h, w, c) its predicted terminal latent (zeros without final_rollout)
    best_sample: jax.Array  # (E, 3) best candidate of the last iteration
    best_score: jax.Array  # (E,) its (aggregated) score
    samples: jax.Array  # (E, S, 3) last iteration's candidates
    scores: jax.Array  # (E, S) their aggregated scores
    elite: jax.Array  # (E, K) indices of the last iteration's elites
    history_best: jax.Array  # (E, I) best aggregated score per iteration
    history_elite: jax.Array  # (E, I) mean elite score per iteration
    latents: jax.Array | None  # (E, R, S, h, w, c) with keep_latents, else None


def plan_deltas(samples, len_traj: int, n_steps=None, action_min=None, action_max=None) -> jax.Array:
    """CEM samples (N, 3) -> per-step deltas (N, L, 3) (`cem_deltas`), with a shorter horizon
    n_steps (N,) in 1..L: the final-yaw term on step n − 1 and steps >= n zero. n = L gives
    exactly `cem_deltas`."""
    kw = {} if action_min is None else {"action_min": action_min, "action_max": action_max}
    samples = jnp.asarray(samples, jnp.float32)
    if n_steps is None:
        return cem_deltas(samples, len_traj, **kw)
    base = cem_deltas(samples.at[:, 2].set(0.0), len_traj, **kw)
    j = jnp.arange(len_traj)[None, :]
    n = jnp.asarray(n_steps, jnp.int32)[:, None]
    yaw = base[..., 2] + (j == n - 1) * (samples[:, 2:3] * math.pi)
    d = jnp.concatenate([base[..., :2], yaw[..., None]], axis=-1)
    return jnp.where((j < n)[..., None], d, 0.0)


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


def _std(x, axis):
    """torch.std: unbiased (n − 1)."""
    return jnp.std(x, axis=axis, ddof=1)


def candidate_keys(episode_keys, repeats: int, n: int):
    """(E,) episode keys -> (E, R, N) rollout keys: split(fold_in(k_e, 1), R·N) in (repeat,
    candidate) order. A CEM iteration draws its rollouts' keys this way from its iteration keys, so
    `rank` with those keys reproduces the iteration's scores."""
    rows = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1), repeats * n))(episode_keys)
    return rows.reshape((episode_keys.shape[0], repeats, n) + rows.shape[2:])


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


def _cem_core(wm: WorldModel, ctx, goal, keys, mu0, std0, n_steps, scorer, cfg: CEMConfig, goal_kind: str):
    """keys: (E,) episode keys; every draw of episode e derives from keys[e] alone."""
    TRACE_COUNT["cem"] += 1
    e = ctx.shape[0]
    S, R, K, Lt = cfg.num_samples, cfg.repeats, cfg.topk, cfg.len_traj
    amin, amax = action_bounds(wm)
    if goal_kind == "latent":
        goal = decode_frames(wm, goal)
    goal_state = scorer.prepare(goal)
    n_cand = jnp.broadcast_to(n_steps[:, None], (e, S))
    run = functools.partial(score_rollouts, wm, ctx, goal_state, scorer=scorer, sampler=cfg.sampler,
                              context=cfg.context)

    def iteration(carry, i):
        mu, std = carry[:2]
        ki = jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)  # (E,) this iteration's episode keys
        samples = mu[:, None] + std[:, None] * jax.vmap(lambda k: D.normal(jax.random.fold_in(k, 0), (S, 3)))(ki)
        d = plan_deltas(samples.reshape(e * S, 3), Lt, n_cand.reshape(e * S), amin, amax).reshape(e, S, Lt, 3)
        raw, lat = run(d, n_cand, candidate_keys(ki, R, S), chunk=cfg.chunk, keep_latents=cfg.keep_latents)
        scores = aggregate_repeats(raw, cfg.aggregate)
        top, idx = jax.lax.top_k(scores, K)
        if cfg.refit == "samples":
            elite = jnp.take_along_axis(samples, idx[..., None], axis=1)
        else:  # NWM: the elites' deltas at the last (active) step
            last = jnp.take_along_axis(d, (n_steps - 1)[:, None, None, None], axis=2)[:, :, 0]
            elite = jnp.take_along_axis(last, idx[..., None], axis=1)
        new = (jnp.mean(elite, axis=1), _std(elite, axis=1), samples, scores, idx)
        if cfg.keep_latents:
            new = new + (lat,)
        return new, (top[:, 0], jnp.mean(top, axis=1))

    # The last iteration's candidates ride in the carry, so only one iteration's worth is kept.
    init = (mu0, std0, jnp.zeros((e, S, 3)), jnp.zeros((e, S)), jnp.zeros((e, K), jnp.int32))
    if cfg.keep_latents:
        init = init + (jnp.zeros((e, R, S) + ctx.shape[2:]),)
    carry, (hist_best, hist_elite) = jax.lax.scan(iteration, init, jnp.arange(cfg.iterations))
    mu, std, samples, scores, idx = carry[:5]
    lat = carry[5] if cfg.keep_latents else None
    hist_best, hist_elite = hist_best.T, hist_elite.T
    best_i = jnp.argmax(scores, axis=1)
    best_sample = jnp.take_along_axis(samples, best_i[:, None, None], axis=1)[:, 0]
    best_score = jnp.max(scores, axis=1)
    # With refit="nwm", mu[2] is already in radians and plan_deltas multiplies it by π again: NWM's plan.
    chosen = mu if cfg.select == "mean" else best_sample
    deltas = plan_deltas(chosen, Lt, n_steps, amin, amax)
    positions, yaw = plan_path(deltas, n_steps, amin, amax)
    if cfg.final_rollout:  # the plan once more, one rollout keyed fold_in(k_e, iterations)
        final = jax.vmap(lambda k: jax.random.fold_in(k, cfg.iterations))(keys)
        raw, term = run(deltas[:, None], n_steps[:, None], final[:, None, None], keep_latents=True)
        score, term = raw[:, 0, 0], term[:, 0, 0]
    else:
        term = jnp.zeros_like(ctx[:, -1])
        score = jnp.full((e,), jnp.nan, jnp.float32)
    return CEMResult(deltas, positions, yaw, mu, std, score, term, best_sample, best_score, samples, scores, idx,
                     hist_best, hist_elite, lat)


_cem_jit = jax.jit(_cem_core, static_argnames=("cfg", "goal_kind"))
_EXECUTABLES: collections.OrderedDict = collections.OrderedDict()
_MAX_EXECUTABLES = 32


def compiled(fn, args: tuple, **static):
    """`fn` (a jitted function) compiled ahead of time for the shapes of `args` and these
    static arguments: (executable taking `args`, compile seconds). Kept in a small LRU cache,
    so every caller with the same signature (`cem_plan`, `Planner`, the evaluation programs,
    the service) shares one compilation."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    sig = (fn, tuple(sorted(static.items())), tree, tuple((tuple(a.shape), str(a.dtype)) for a in leaves))
    hit = _EXECUTABLES.get(sig)
    if hit is not None:
        _EXECUTABLES.move_to_end(sig)
        return hit
    t0 = time.perf_counter()
    spec = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args)
    exe = fn.lower(*spec, **static).compile()
    _EXECUTABLES[sig] = (exe, time.perf_counter() - t0)
    while len(_EXECUTABLES) > _MAX_EXECUTABLES:
        _EXECUTABLES.popitem(last=False)
    return _EXECUTABLES[sig]


def _executable(args: tuple, cfg: CEMConfig, goal_kind: str):
    """The planner compiled for these argument shapes and this config (see `compiled`)."""
    return compiled(_cem_jit, args, cfg=cfg, goal_kind=goal_kind)


def initial_distribution(wm: WorldModel, cfg: CEMConfig, e: int, mu=None, scale=None) -> tuple[jax.Array, jax.Array]:
    """(E, 3) initial mean and std: explicit arguments, else cfg.mu/scale, else the dataset's."""
    spec = wm.spec
    m = mu if mu is not None else cfg.mu if cfg.mu is not None else spec.cem_mu
    s = scale if scale is not None else cfg.scale if cfg.scale is not None else spec.cem_var_scale
    if m is None or s is None:
        raise MWMError(f"dataset {spec.name!r} has no CEM initial mean/scale (cem_mu, cem_var_scale in datasets.yaml): "
                       "pass CEMConfig(mu=..., scale=...) or --cem-mu/--cem-scale")
    m, s = jnp.asarray(m, jnp.float32), jnp.asarray(s, jnp.float32)
    return jnp.broadcast_to(m, (e, 3)), jnp.broadcast_to(s, (e, 3))


def episode_keys(key, e: int):
    """One key -> E episode keys (`jax.random.split`); E episode keys pass through."""
    keys = row_keys(key, e)
    if keys.shape[0] != e:
        raise MWMError(f"CEM: {keys.shape[0]} episode keys for {e} episodes (pass one key or one per episode)")
    return keys


def _prepare_call(wm, cfg: CEMConfig, ctx_latents, goal, scorer, goal_kind, mu, scale, n_steps):
    if goal_kind not in ("image", "latent"):
        raise MWMError(f"goal_kind must be 'image' or 'latent', got {goal_kind!r}")
    ctx_latents = jnp.asarray(ctx_latents, jnp.float32)
    if ctx_latents.ndim != 5:
        raise MWMError(f"ctx_latents must be (E, ctx, h, w, c), got shape {ctx_latents.shape}")
    e = ctx_latents.shape[0]
    m, s = initial_distribution(wm, cfg, e, mu, scale)
    if n_steps is None:
        n = jnp.full((e,), cfg.len_traj, jnp.int32)
    else:
        n = jnp.broadcast_to(jnp.asarray(n_steps, jnp.int32), (e,))
        if not bool(jnp.all((n >= 1) & (n <= cfg.len_traj))):
            raise MWMError(f"n_steps must lie in 1..{cfg.len_traj}, got {n.tolist()}")
    goal = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), goal)
    return ctx_latents, goal, m, s, n


def cem_plan(wm: WorldModel, ctx_latents, goal, key, cfg: CEMConfig = CEMConfig(), scorer=None, *,
             goal_kind: str = "image", mu=None, scale=None, n_steps=None) -> CEMResult:
    """Plan for a batch of E episodes with one compiled function.

    ctx_latents: (E, ctx, h, w, c) · goal: what the scorer compares against, per episode — for
    the default −LPIPS scorer goal images (E, H, W, 3) in [−1, 1], or goal latents
    (E, h, w, c) with goal_kind="latent" (decoded first) · key: one PRNG key (split into E
    episode keys) or (E,) episode keys; episode e's plan depends only on its own inputs and key ·
    scorer: None (−LPIPS with the cached pretrained AlexNet weights), a scorer object or a callable (see
    `FunctionScorer`) · mu, scale: (3,) or (E, 3) initial distribution (default: cfg, then the
    dataset's) · n_steps: None or (E,) int remaining horizon in 1..L (closed-loop replanning).
    A second call with the same shapes and config reuses the compilation.
    """
    scorer = as_scorer(default_scorer() if scorer is None else scorer)
    ctx_latents, goal, m, s, n = _prepare_call(wm, cfg, ctx_latents, goal, scorer, goal_kind, mu, scale, n_steps)
    args = (wm, ctx_latents, goal, episode_keys(key, ctx_latents.shape[0]), m, s, n, scorer)
    exe, _ = _executable(args, dataclasses.replace(cfg, mu=None, scale=None), goal_kind)  # mu, scale are traced
    return exe(*args)


class Planner:
    """The CEM planner compiled ahead of time for one batch shape: E episodes of context latents
    like `ctx_example`, goals like `goal_example` (arrays or jax.ShapeDtypeStruct). Calls with
    other shapes raise; `compile_s` is the compilation time (of the shared executable, see
    `_executable`). Used by the evaluation programs and the inference service."""

    def __init__(self, wm: WorldModel, cfg: CEMConfig, scorer, ctx_example, goal_example, *, goal_kind: str = "image"):
        self.cfg, self.scorer, self.goal_kind = cfg, as_scorer(scorer), goal_kind
        self.ctx_shape = tuple(ctx_example.shape)
        self.goal_shape = jax.tree_util.tree_map(lambda a: tuple(a.shape), goal_example)
        e = self.ctx_shape[0]
        m, s = initial_distribution(wm, cfg, e)
        f32 = lambda a: jax.ShapeDtypeStruct(a.shape, jnp.float32)  # noqa: E731
        args = (wm, f32(ctx_example), jax.tree_util.tree_map(f32, goal_example), episode_keys(jax.random.PRNGKey(0), e),
                m, s, jnp.full((e,), cfg.len_traj, jnp.int32), self.scorer)
        self._exe, self.compile_s = _executable(args, dataclasses.replace(cfg, mu=None, scale=None), goal_kind)

    @property
    def episodes(self) -> int:
        return self.ctx_shape[0]

    def __call__(self, wm: WorldModel, ctx_latents, goal, key, *, mu=None, scale=None, n_steps=None) -> CEMResult:
        ctx_latents, goal, m, s, n = _prepare_call(wm, self.cfg, ctx_latents, goal, self.scorer, self.goal_kind, mu, scale,
                                                   n_steps)
        if tuple(ctx_latents.shape) != self.ctx_shape:
            raise MWMError(f"this planner was compiled for context latents {self.ctx_shape}, got {tuple(ctx_latents.shape)}")
        got = jax.tree_util.tree_map(lambda a: tuple(a.shape), goal)
        if got != self.goal_shape:
            raise MWMError(f"this planner was compiled for goals {self.goal_shape}, got {got}")
        return self._exe(wm, ctx_latents, goal, episode_keys(key, self.episodes), m, s, n, self.scorer)


# ============================================================================ ranking
@dataclasses.dataclass(frozen=True)
class RankConfig:
    """Ranking given candidate action sequences with the CEM's rollouts and scorers: each
    candidate rolled out `repeats` times, its score the best or mean over them (`aggregate`);
    sampler, chunk and context as in CEMConfig. Hashable (a static argument)."""

    repeats: int = 1
    aggregate: str = "best"
    sampler: SamplerConfig = SamplerConfig("ddim", 5)
    chunk: int = 0
    context: str = "latent"
    keep_latents: bool = False

    def __post_init__(self):
        if self.repeats < 1:
            raise MWMError(f"rank repeats must be >= 1, got {self.repeats}")
        if self.aggregate not in ("best", "mean"):
            raise MWMError(f"rank aggregate must be 'best' or 'mean', got {self.aggregate!r}")
        if self.context not in CONTEXT_MODES:
            raise MWMError(f"rank context must be one of {CONTEXT_MODES}, got {self.context!r}")
        if self.chunk < 0:
            raise MWMError(f"rank chunk must be >= 0, got {self.chunk}")

    @staticmethod
    def from_cem(cfg: CEMConfig, **kw) -> RankConfig:
        """The ranking that scores candidates as this CEM configuration does."""
        base = dict(repeats=cfg.repeats, aggregate=cfg.aggregate, sampler=cfg.sampler, chunk=cfg.chunk, context=cfg.context)
        return RankConfig(**{**base, **kw})


class RankResult(NamedTuple):
    """Per episode e (E rows) and candidate n (N)."""

    scores: jax.Array  # (E, N) aggregated over repeats (higher is better)
    raw: jax.Array  # (E, R, N) every rollout's score
    best: jax.Array  # (E,) int index of the best candidate
    best_score: jax.Array  # (E,)
    positions: jax.Array  # (E, N, L, 2) the candidates' waypoints (spacing units, held after step n)
    yaw: jax.Array  # (E, N) their final yaw
    latents: jax.Array | None  # (E, R, N, h, w, c) terminal latents with keep_latents, else None


def _rank_core(wm: WorldModel, ctx, goal, keys, deltas, n_steps, scorer, cfg: RankConfig, goal_kind: str):
    """keys: (E, R, N) rollout keys."""
    TRACE_COUNT["rank"] += 1
    e, n, lt = deltas.shape[:3]
    if goal_kind == "latent":
        goal = decode_frames(wm, goal)
    raw, lat = score_rollouts(wm, ctx, scorer.prepare(goal), deltas, n_steps, keys, scorer, cfg.sampler,
                              context=cfg.context, chunk=cfg.chunk, keep_latents=cfg.keep_latents)
    scores = aggregate_repeats(raw, cfg.aggregate)
    amin, amax = action_bounds(wm)
    pos, yaw = plan_path(deltas.reshape(e * n, lt, 3), n_steps.reshape(e * n), amin, amax)
    return RankResult(scores, raw, jnp.argmax(scores, axis=1), jnp.max(scores, axis=1), pos.reshape(e, n, lt, 2),
                      yaw.reshape(e, n), lat)


_rank_jit = jax.jit(_rank_core, static_argnames=("cfg", "goal_kind"))


def rank_keys(key, e: int, repeats: int, n: int):
    """One key, (E,) episode keys (`candidate_keys` of each) or (E, R, N) rollout keys -> (E, R, N)."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (3 if typed else 4):
        if tuple(key.shape[:3]) != (e, repeats, n):
            raise MWMError(f"rank: rollout keys of shape {tuple(key.shape[:3])} for (E, R, N) = {(e, repeats, n)}")
        return key
    return _candidate_keys_jit(episode_keys(key, e), repeats, n)


_candidate_keys_jit = jax.jit(candidate_keys, static_argnums=(1, 2))


def _prepare_rank(wm, ctx_latents, goal, candidates, n_steps, goal_kind):
    if goal_kind not in ("image", "latent"):
        raise MWMError(f"goal_kind must be 'image' or 'latent', got {goal_kind!r}")
    ctx_latents = jnp.asarray(ctx_latents, jnp.float32)
    candidates = jnp.asarray(candidates, jnp.float32)
    if ctx_latents.ndim != 5:
        raise MWMError(f"ctx_latents must be (E, ctx, h, w, c), got shape {ctx_latents.shape}")
    e = ctx_latents.shape[0]
    if candidates.ndim != 4 or candidates.shape[0] != e or candidates.shape[-1] != 3:
        raise MWMError(f"candidates must be (E={e}, N, L, 3) normalised per-step actions, got shape {candidates.shape}")
    lt = candidates.shape[2]
    if n_steps is None:
        n = jnp.full(candidates.shape[:2], lt, jnp.int32)
    else:
        n = jnp.asarray(n_steps, jnp.int32)
        n = jnp.broadcast_to(n[:, None] if n.ndim == 1 else n, candidates.shape[:2])
    goal = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), goal)
    return ctx_latents, goal, candidates, n


def rank(wm: WorldModel, ctx_latents, goal, candidates, key, cfg: RankConfig = RankConfig(), scorer=None, *,
         goal_kind: str = "image", n_steps=None) -> RankResult:
    """Score given candidate action sequences of E episodes and pick the best, one compiled graph
    sharing the CEM's rollout and scorers (`score_rollouts`).

    ctx_latents (E, ctx, h, w, c) · goal as for `cem_plan` · candidates (E, N, L, 3) normalised
    per-step actions (the CEM's `deltas`; e.g. a policy's proposals) · key: one key, (E,) episode
    keys or (E, R, N) rollout keys (`rank_keys`) · n_steps: None, (E,) or (E, N) active steps in
    1..L (a shorter candidate is padded; its terminal is the prediction of its last step).
    """
    scorer = as_scorer(default_scorer() if scorer is None else scorer)
    ctx_latents, goal, candidates, n = _prepare_rank(wm, ctx_latents, goal, candidates, n_steps, goal_kind)
    keys = rank_keys(key, ctx_latents.shape[0], cfg.repeats, candidates.shape[1])
    args = (wm, ctx_latents, goal, keys, candidates, n, scorer)
    exe, _ = compiled(_rank_jit, args, cfg=cfg, goal_kind=goal_kind)
    return exe(*args)


class Ranker:
    """`rank` compiled ahead of time for one shape: E episodes like `ctx_example`, goals like
    `goal_example`, N candidates of L steps (arrays or jax.ShapeDtypeStruct). `compile_s` is the
    compilation time of the shared executable."""

    def __init__(self, wm: WorldModel, cfg: RankConfig, scorer, ctx_example, goal_example, num_candidates: int,
                 len_traj: int, *, goal_kind: str = "image"):
        self.cfg, self.scorer, self.goal_kind = cfg, as_scorer(scorer), goal_kind
        self.ctx_shape = tuple(ctx_example.shape)
        self.goal_shape = jax.tree_util.tree_map(lambda a: tuple(a.shape), goal_example)
        e = self.ctx_shape[0]
        self.cand_shape = (e, num_candidates, len_traj, 3)
        f32 = lambda a: jax.ShapeDtypeStruct(tuple(a.shape), jnp.float32)  # noqa: E731
        keys = rank_keys(jax.random.PRNGKey(0), e, cfg.repeats, num_candidates)
        args = (wm, f32(ctx_example), jax.tree_util.tree_map(f32, goal_example), keys,
                jax.ShapeDtypeStruct(self.cand_shape, jnp.float32), jax.ShapeDtypeStruct((e, num_candidates), jnp.int32),
                self.scorer)
        self._exe, self.compile_s = compiled(_rank_jit, args, cfg=cfg, goal_kind=goal_kind)

    def __call__(self, wm: WorldModel, ctx_latents, goal, candidates, key, *, n_steps=None) -> RankResult:
        ctx_latents, goal, candidates, n = _prepare_rank(wm, ctx_latents, goal, candidates, n_steps, self.goal_kind)
        got = (tuple(ctx_latents.shape), jax.tree_util.tree_map(lambda a: tuple(a.shape), goal), tuple(candidates.shape))
        if got != (self.ctx_shape, self.goal_shape, self.cand_shape):
            raise MWMError(f"this ranker was compiled for context, goals, candidates {self.ctx_shape}, {self.goal_shape}, "
                           f"{self.cand_shape}; got {got[0]}, {got[1]}, {got[2]}")
        keys = rank_keys(key, self.ctx_shape[0], self.cfg.repeats, self.cand_shape[1])
        return self._exe(wm, ctx_latents, goal, keys, candidates, n, self.scorer)


# ============================================================================ executing a plan
def plan_poses(positions, deltas, spacing: float) -> jax.Array:
    """The plan's poses in the start frame, metric: positions (..., L, 2) in spacing units and
    deltas (..., L, 3) -> (..., L, 3) (x, y in metres, cumulative yaw)."""
    return jnp.concatenate([jnp.asarray(positions) * spacing, jnp.cumsum(jnp.asarray(deltas)[..., 2:3], axis=-2)], axis=-1)


def to_world(start_pose, local_poses) -> jax.Array:
    """Start-frame poses (..., L, 3) -> world poses, start_pose (..., 3) (x, y, yaw)."""
    start_pose, local_poses = jnp.asarray(start_pose), jnp.asarray(local_poses)
    c, s = jnp.cos(start_pose[..., 2])[..., None], jnp.sin(start_pose[..., 2])[..., None]
    x = start_pose[..., None, 0] + c * local_poses[..., 0] - s * local_poses[..., 1]
    y = start_pose[..., None, 1] + s * local_poses[..., 0] + c * local_poses[..., 1]
    yaw = start_pose[..., None, 2] + local_poses[..., 2]
    return jnp.stack([x, y, jnp.arctan2(jnp.sin(yaw), jnp.cos(yaw))], axis=-1)


def action_to(pose, target) -> jax.Array:
    """The robot action (dx, dy, dyaw) in the frame of `pose` (..., 3) that lands on `target`."""
    pose, target = jnp.asarray(pose), jnp.asarray(target)
    d = target[..., :2] - pose[..., :2]
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    dyaw = target[..., 2] - pose[..., 2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                      jnp.arctan2(jnp.sin(dyaw), jnp.cos(dyaw))], axis=-1)
