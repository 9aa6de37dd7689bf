"""NWM's CEM planner (`planning_eval.py`), the whole plan for a batch of episodes one compiled
function.

Each candidate is a sample (normalised dx, dy, final-yaw fraction) ~ N(mu, std), turned into L
per-step deltas by `mwmjax.data.actions.cem_deltas`, rolled out `repeats` times with independent
noise, scored (default: −LPIPS of the decoded, clipped terminal frame to the goal image; "best"
or "mean" over repeats) and the top-k refit mu and std. Iterations × samples × repeats × rollout
steps × denoising steps are one jitted function (`cem_core`); `CEMConfig.chunk` bounds how many
candidates run through the model at once (`lax.map` over chunks). Rollouts, keys and scoring:
`mwmjax.planning.rollout`.

A difference from NWM, on purpose (docs/differences.md): NWM refits its third coordinate to the
elites' last-step yaw delta (sample·π, radians) while it samples that coordinate as a fraction
of π, and applies mu·π again to the final plan (so the final yaw term is π²·mean).
`refit="samples"` (default) refits to the samples themselves; `refit="nwm"` reproduces NWM
exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mwmjax import diffusion as D
from mwmjax.compilation import Program, abstract, compiled
from mwmjax.data.actions import cem_deltas
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.model import WorldModel
from mwmjax.planning.rollout import (
    CONTEXT_MODES,
    action_bounds,
    aggregate_repeats,
    candidate_keys,
    episode_inputs,
    episode_keys,
    plan_path,
    prepare_goals,
    score_rollouts,
)
from mwmjax.planning.scorers import as_scorer, default_scorer


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """NWM's CEM. Paper settings: benchmark (Table III) 120 samples, 1 iteration, 3 repeats,
    "best"; robot 3 iterations, 1 repeat. Hashable (a static argument of the compiled planner).

    mu, scale: initial mean and std of (dx, dy, final-yaw fraction); None: the dataset's
    cem_mu / cem_var_scale (datasets.yaml). refit: "samples" (refit to the elite samples) or
    "nwm" (NWM's last-step-delta refit). select: the returned plan is the refit mean ("mean",
    NWM) or the best candidate of the last iteration ("best"). chunk: candidates per model call
    (0: all at once). context: "latent" or "pixel" (see `mwmjax.planning.rollout`). final_rollout:
    roll out the returned plan once more for its predicted terminal frame and score. keep_latents:
    also return every candidate's terminal latent of the last iteration (E, R, S, h, w, c)."""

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

    def static(self) -> CEMConfig:
        """The settings the compiled planner is specialised on: this config without mu and scale,
        which it takes as traced arguments (one compilation serves any initial distribution)."""
        return dataclasses.replace(self, mu=None, scale=None)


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


def _std(x, axis):
    """torch.std: unbiased (n − 1)."""
    return jnp.std(x, axis=axis, ddof=1)


def cem_core(wm: WorldModel, ctx, goal, keys, mu0, std0, n_steps, scorer, cfg: CEMConfig, goal_kind: str) -> CEMResult:
    """The plan, traceable: ctx (E, ctx, h, w, c) · goal as for `cem_plan` · keys (E,) episode
    keys (every draw of episode e derives from keys[e] alone) · mu0, std0 (E, 3) · n_steps (E,)."""
    e = ctx.shape[0]
    S, R, K, Lt = cfg.num_samples, cfg.repeats, cfg.topk, cfg.len_traj
    amin, amax = action_bounds(wm)
    goal_state = prepare_goals(wm, scorer, goal, goal_kind)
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


cem_jit = jax.jit(cem_core, static_argnames=("cfg", "goal_kind"))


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


def plan_inputs(wm: WorldModel, cfg: CEMConfig, ctx_latents, goal, goal_kind: str, mu=None, scale=None, n_steps=None):
    """The host side of a plan call: -> (context latents, goals, mu0, std0 (E, 3), n_steps (E,))."""
    ctx_latents, goal = episode_inputs(ctx_latents, goal, goal_kind)
    e = ctx_latents.shape[0]
    m, s = initial_distribution(wm, cfg, e, mu, scale)
    if n_steps is None:
        n = jnp.full((e,), cfg.len_traj, jnp.int32)
    else:
        n = jnp.broadcast_to(jnp.asarray(n_steps, jnp.int32), (e,))
        if not bool(jnp.all((n >= 1) & (n <= cfg.len_traj))):
            raise MWMError(f"n_steps must lie in 1..{cfg.len_traj}, got {n.tolist()}")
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
    A second call with the same shapes and config reuses the compilation (`compilation.compiled`).
    """
    scorer = as_scorer(default_scorer() if scorer is None else scorer)
    ctx_latents, goal, m, s, n = plan_inputs(wm, cfg, ctx_latents, goal, goal_kind, mu, scale, n_steps)
    args = (wm, ctx_latents, goal, episode_keys(key, ctx_latents.shape[0]), m, s, n, scorer)
    exe, _ = compiled(cem_jit, args, cfg=cfg.static(), goal_kind=goal_kind)
    return exe(*args)


class Planner:
    """The CEM planner compiled ahead of time for one batch shape: E episodes of context latents
    like `ctx_example`, goals like `goal_example` (arrays or jax.ShapeDtypeStruct). Calls with
    other shapes raise; `compile_s` is the compilation time (of the executable it shares with
    `cem_plan` and every other planner of this signature). Used by the evaluation programs and the
    inference service."""

    def __init__(self, wm: WorldModel, cfg: CEMConfig, scorer, ctx_example, goal_example, *, goal_kind: str = "image"):
        self.cfg, self.scorer, self.goal_kind = cfg, as_scorer(scorer), goal_kind
        self.episodes = e = ctx_example.shape[0]
        m, s = initial_distribution(wm, cfg, e)
        args = (wm, abstract(ctx_example, jnp.float32), abstract(goal_example, jnp.float32),
                episode_keys(jax.random.PRNGKey(0), e), m, s, jnp.full((e,), cfg.len_traj, jnp.int32), self.scorer)
        self.program = Program("planner", cem_jit, args, {1: "context latents", 2: "goals"}, cfg=cfg.static(),
                               goal_kind=goal_kind)
        self.compile_s = self.program.compile_s

    def __call__(self, wm: WorldModel, ctx_latents, goal, key, *, mu=None, scale=None, n_steps=None) -> CEMResult:
        ctx_latents, goal, m, s, n = plan_inputs(wm, self.cfg, ctx_latents, goal, self.goal_kind, mu, scale, n_steps)
        return self.program(wm, ctx_latents, goal, episode_keys(key, self.episodes), m, s, n, self.scorer)
