"""Ranking given candidate action sequences (E episodes × N candidates × L steps, e.g. a policy's
proposals): each is rolled out and scored by the same function as the CEM's candidates
(`rollout.score_rollouts`), giving per-candidate scores and the best, in one compiled graph."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mwmjax.compilation import Program, abstract, compiled
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.model import WorldModel
from mwmjax.planning import rollout as R
from mwmjax.planning.cem import CEMConfig
from mwmjax.planning.scorers import as_scorer, default_scorer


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
        if self.context not in R.CONTEXT_MODES:
            raise MWMError(f"rank context must be one of {R.CONTEXT_MODES}, got {self.context!r}")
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


def rank_core(wm: WorldModel, ctx, goal, keys, deltas, n_steps, scorer, cfg: RankConfig, goal_kind: str) -> RankResult:
    """The ranking, traceable: keys (E, R, N) rollout keys · deltas (E, N, L, 3) · n_steps (E, N)."""
    e, n, lt = deltas.shape[:3]
    raw, lat = R.score_rollouts(wm, ctx, R.prepare_goals(wm, scorer, goal, goal_kind), deltas, n_steps, keys, scorer,
                              cfg.sampler, context=cfg.context, chunk=cfg.chunk, keep_latents=cfg.keep_latents)
    scores = R.aggregate_repeats(raw, cfg.aggregate)
    amin, amax = R.action_bounds(wm)
    pos, yaw = R.plan_path(deltas.reshape(e * n, lt, 3), n_steps.reshape(e * n), amin, amax)
    return RankResult(scores, raw, jnp.argmax(scores, axis=1), jnp.max(scores, axis=1), pos.reshape(e, n, lt, 2),
                      yaw.reshape(e, n), lat)


rank_jit = jax.jit(rank_core, static_argnames=("cfg", "goal_kind"))
_candidate_keys_jit = jax.jit(R.candidate_keys, static_argnums=(1, 2))


def rank_keys(key, e: int, repeats: int, n: int):
    """One key, (E,) episode keys (`rollout.candidate_keys` of each) or (E, R, N) rollout keys -> (E, R, N)."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (3 if typed else 4):
        if tuple(key.shape[:3]) != (e, repeats, n):
            raise MWMError(f"rank: rollout keys of shape {tuple(key.shape[:3])} for (E, R, N) = {(e, repeats, n)}")
        return key
    return _candidate_keys_jit(R.episode_keys(key, e), repeats, n)


def rank_inputs(ctx_latents, goal, candidates, goal_kind: str, n_steps=None):
    """The host side of a rank call: -> (context latents, goals, candidates (E, N, L, 3), n_steps (E, N))."""
    ctx_latents, goal = R.episode_inputs(ctx_latents, goal, goal_kind)
    candidates = jnp.asarray(candidates, jnp.float32)
    e = ctx_latents.shape[0]
    if candidates.ndim != 4 or candidates.shape[0] != e or candidates.shape[-1] != 3:
        raise MWMError(f"candidates must be (E={e}, N, L, 3) normalised per-step actions, got shape {candidates.shape}")
    lt = candidates.shape[2]
    if n_steps is None:
        n = jnp.full(candidates.shape[:2], lt, jnp.int32)
    else:
        n = jnp.asarray(n_steps, jnp.int32)
        n = jnp.broadcast_to(n[:, None] if n.ndim == 1 else n, candidates.shape[:2])
    return ctx_latents, goal, candidates, n


def rank(wm: WorldModel, ctx_latents, goal, candidates, key, cfg: RankConfig = RankConfig(), scorer=None, *,
         goal_kind: str = "image", n_steps=None) -> RankResult:
    """Score given candidate action sequences of E episodes and pick the best, one compiled graph
    sharing the CEM's rollout and scorers (`R.score_rollouts`).

    ctx_latents (E, ctx, h, w, c) · goal as for `cem_plan` · candidates (E, N, L, 3) normalised
    per-step actions (the CEM's `deltas`; e.g. a policy's proposals) · key: one key, (E,) episode
    keys or (E, R, N) rollout keys (`rank_keys`) · n_steps: None, (E,) or (E, N) active steps in
    1..L (a shorter candidate is padded; its terminal is the prediction of its last step).
    """
    scorer = as_scorer(default_scorer() if scorer is None else scorer)
    ctx_latents, goal, candidates, n = rank_inputs(ctx_latents, goal, candidates, goal_kind, n_steps)
    keys = rank_keys(key, ctx_latents.shape[0], cfg.repeats, candidates.shape[1])
    args = (wm, ctx_latents, goal, keys, candidates, n, scorer)
    exe, _ = compiled(rank_jit, args, cfg=cfg, goal_kind=goal_kind)
    return exe(*args)


class Ranker:
    """`rank` compiled ahead of time for one shape: E episodes like `ctx_example`, goals like
    `goal_example`, N candidates of L steps (arrays or jax.ShapeDtypeStruct). Calls with other
    shapes raise; `compile_s` is the compilation time of the shared executable."""

    def __init__(self, wm: WorldModel, cfg: RankConfig, scorer, ctx_example, goal_example, num_candidates: int,
                 len_traj: int, *, goal_kind: str = "image"):
        self.cfg, self.scorer, self.goal_kind = cfg, as_scorer(scorer), goal_kind
        self.episodes = e = ctx_example.shape[0]
        self.num_candidates = num_candidates
        args = (wm, abstract(ctx_example, jnp.float32), abstract(goal_example, jnp.float32),
                rank_keys(jax.random.PRNGKey(0), e, cfg.repeats, num_candidates),
                jax.ShapeDtypeStruct((e, num_candidates, len_traj, 3), jnp.float32),
                jax.ShapeDtypeStruct((e, num_candidates), jnp.int32), self.scorer)
        self.program = Program("ranker", rank_jit, args, {1: "context latents", 2: "goals", 4: "candidates"},
                               cfg=cfg, goal_kind=goal_kind)
        self.compile_s = self.program.compile_s

    def __call__(self, wm: WorldModel, ctx_latents, goal, candidates, key, *, n_steps=None) -> RankResult:
        ctx_latents, goal, candidates, n = rank_inputs(ctx_latents, goal, candidates, self.goal_kind, n_steps)
        keys = rank_keys(key, self.episodes, self.cfg.repeats, self.num_candidates)
        return self.program(wm, ctx_latents, goal, keys, candidates, n, self.scorer)
