"""mwmjax.planning.rank: it scores candidates exactly as the CEM does (its last iteration's scores and
its final plan's score come back from `rank` with the same keys), it picks the truth where the
goal is the truth's own prediction, shorter candidates are padded without changing their scores,
chunking and batching do not change scores, and bad shapes get a clear error."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.planning.cem import CEMConfig, cem_plan, plan_deltas
from mwmjax.planning.rank import RankConfig, Ranker, rank, rank_keys
from mwmjax.planning.rollout import decode_frames, rollout_jit
from mwmjax.planning.scorers import PixelScorer, PoseScorer

S1 = SamplerConfig("ddim", 2)
CEM = CEMConfig(num_samples=6, topk=2, iterations=2, repeats=2, len_traj=3, sampler=S1, mu=(0.2, 0.0, 0.0),
                scale=(0.3, 0.3, 0.3))


@pytest.fixture(scope="module")
def goal():
    return jnp.asarray(np.random.default_rng(11).uniform(-1, 1, (2, 32, 32, 3)), jnp.float32)


@pytest.fixture(scope="module")
def planned(wm, ctx, goal):
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    return keys, cem_plan(wm, ctx, goal, keys, CEM, PixelScorer())


@pytest.mark.parametrize("aggregate", ["best", "mean"])
def test_rank_of_the_cems_last_candidates_equals_its_scores(wm, ctx, goal, planned, aggregate):
    """The last iteration's candidates, ranked with that iteration's episode keys
    fold_in(k_e, I − 1), score what the CEM scored them (the same rollouts and scorer)."""
    keys, r = planned
    cfg = CEM if aggregate == "best" else dataclasses.replace(CEM, aggregate="mean")
    if aggregate == "mean":
        r = cem_plan(wm, ctx, goal, keys, cfg, PixelScorer())
    cand = plan_deltas(r.samples.reshape(-1, 3), 3).reshape(2, 6, 3, 3)
    last = jax.vmap(lambda k: jax.random.fold_in(k, CEM.iterations - 1))(keys)
    got = rank(wm, ctx, goal, cand, last, RankConfig.from_cem(cfg), PixelScorer())
    np.testing.assert_allclose(np.asarray(got.scores), np.asarray(r.scores), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(got.best), np.argmax(np.asarray(r.scores), axis=1))
    np.testing.assert_allclose(np.asarray(got.best_score), np.asarray(r.best_score), rtol=1e-6, atol=1e-7)
    assert got.raw.shape == (2, 2, 6) and np.ptp(np.asarray(got.scores), axis=1).min() > 0


def test_rank_reproduces_the_cems_scores_at_a_shortened_horizon(wm, ctx, goal):
    """With n < L active steps the CEM rolls its candidates out as `plan_deltas(samples, L, n)`
    (the final-yaw term on step n − 1, nothing after): ranking those deltas for n steps with the
    last iteration's keys gives the CEM's scores (an image scorer sees the yaw term)."""
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    n = jnp.asarray([2, 1], jnp.int32)
    r = cem_plan(wm, ctx, goal, keys, CEM, PixelScorer(), n_steps=n)
    n_cand = jnp.repeat(n, 6)
    cand = plan_deltas(r.samples.reshape(-1, 3), 3, n_cand).reshape(2, 6, 3, 3)
    last = jax.vmap(lambda k: jax.random.fold_in(k, CEM.iterations - 1))(keys)
    got = rank(wm, ctx, goal, cand, last, RankConfig.from_cem(CEM), PixelScorer(), n_steps=n_cand.reshape(2, 6))
    np.testing.assert_allclose(np.asarray(got.scores), np.asarray(r.scores), rtol=1e-6, atol=1e-7)


def test_rank_of_the_cems_final_plan_equals_its_score(wm, ctx, goal, planned):
    """The plan (the refit mean) ranked alone with the final rollout's keys fold_in(k_e, I) gets
    the CEM's `score`; another key gives another score (the keys reach the rollout)."""
    keys, r = planned
    final = jax.vmap(lambda k: jax.random.fold_in(k, CEM.iterations))(keys)
    cfg = RankConfig(sampler=S1)
    got = rank(wm, ctx, goal, r.deltas[:, None], final[:, None, None], cfg, PixelScorer())
    np.testing.assert_allclose(np.asarray(got.scores[:, 0]), np.asarray(r.score), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(got.positions[:, 0]), np.asarray(r.positions), rtol=1e-6, atol=1e-7)
    other = rank(wm, ctx, goal, r.deltas[:, None], jax.random.PRNGKey(99), cfg, PixelScorer())
    assert np.abs(np.asarray(other.scores[:, 0]) - np.asarray(r.score)).min() > 1e-4


def _candidates(seed: int, e: int = 2, n: int = 5, lt: int = 3):
    return jnp.asarray(np.random.default_rng(seed).uniform(-0.6, 0.6, (e, n, lt, 3)), jnp.float32)


def test_rank_picks_the_truth_whose_prediction_is_the_goal(wm, ctx):
    """The goal is the decoded prediction of candidate `truth` under its own rollout key: the
    pixel score of the truth is exactly 0, every other candidate's is below it."""
    cand = _candidates(1)
    truth = np.array([3, 1])
    cfg = RankConfig(sampler=S1)
    keys = rank_keys(jax.random.PRNGKey(5), 2, 1, 5)
    rows = np.arange(2)
    term = rollout_jit(wm, ctx, cand[rows, truth], 1 / 128, keys[rows, 0, truth], sampler=S1, return_all=False)
    goal = decode_frames(wm, term)
    got = rank(wm, ctx, goal, cand, jax.random.PRNGKey(5), cfg, PixelScorer())
    np.testing.assert_array_equal(np.asarray(got.best), truth)
    s = np.asarray(got.scores)
    np.testing.assert_allclose(s[rows, truth], 0.0, atol=1e-6)
    others = np.delete(s, truth + 5 * rows)
    assert others.max() < -1e-3
    # The pose scorer (model-free) agrees when the goal is the truth's final pose.
    pose_goal = jnp.concatenate([got.positions[rows, truth, -1], got.yaw[rows, truth][:, None]], axis=-1)
    by_pose = rank(wm, ctx, pose_goal, cand, jax.random.PRNGKey(5), cfg, PoseScorer(yaw_weight=1.0))
    np.testing.assert_array_equal(np.asarray(by_pose.best), truth)


def test_padded_candidates_chunks_and_batches_do_not_change_scores(wm, ctx, goal):
    """A candidate of n < L steps padded to L with n_steps = n scores as the unpadded one; chunking
    and ranking one episode alone (with its own keys) give the same scores."""
    cand = _candidates(2, lt=2)
    keys = rank_keys(jax.random.PRNGKey(6), 2, 2, 5)
    cfg = RankConfig(repeats=2, sampler=S1)
    base = rank(wm, ctx, goal, cand, keys, cfg, PixelScorer())
    padded = jnp.concatenate([cand, _candidates(3, lt=2)], axis=2)  # two junk steps after the real two
    pad = rank(wm, ctx, goal, padded, keys, cfg, PixelScorer(), n_steps=jnp.array([2, 2]))
    np.testing.assert_allclose(np.asarray(pad.raw), np.asarray(base.raw), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pad.positions[:, :, -1]), np.asarray(base.positions[:, :, -1]), rtol=1e-6)
    chunked = rank(wm, ctx, goal, cand, keys, dataclasses.replace(cfg, chunk=3), PixelScorer())
    np.testing.assert_allclose(np.asarray(chunked.raw), np.asarray(base.raw), rtol=1e-5, atol=1e-6)
    one = rank(wm, ctx[1:], goal[1:], cand[1:], keys[1:], cfg, PixelScorer())
    np.testing.assert_allclose(np.asarray(one.raw[0]), np.asarray(base.raw[1]), rtol=1e-5, atol=1e-6)
    # the ranker compiled ahead of time is the same graph
    ranker = Ranker(wm, cfg, PixelScorer(), ctx, goal, 5, 2)
    np.testing.assert_array_equal(np.asarray(ranker(wm, ctx, goal, cand, keys).raw), np.asarray(base.raw))
    with pytest.raises(MWMError, match="compiled for"):
        ranker(wm, ctx, goal, padded, keys)


def test_rank_errors(wm, ctx, goal):
    with pytest.raises(MWMError, match="candidates must be"):
        rank(wm, ctx, goal, jnp.zeros((2, 3, 3)), jax.random.PRNGKey(0), RankConfig(sampler=S1), PixelScorer())
    with pytest.raises(MWMError, match="rollout keys"):
        rank(wm, ctx, goal, _candidates(0), jax.random.split(jax.random.PRNGKey(0), 2 * 4).reshape(2, 1, 4, 2),
             RankConfig(sampler=S1), PixelScorer())
    with pytest.raises(MWMError, match="aggregate"):
        RankConfig(aggregate="max")
