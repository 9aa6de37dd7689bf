"""mwmjax.planning: per-row samplers against the parity-tested diffusion samplers, sliding-context
rollouts, time mode, NWM's CEM parameterisation (fixture parity), CEM convergence to a known
optimum, no recompilation, chunk invariance, the refit rules, LPIPS scoring and plan execution."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from mwmjax import diffusion as D
from mwmjax.compilation import TraceCounter
from mwmjax.data import actions as A
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.geometry import action_to, plan_poses, to_world
from mwmjax.lpips import LPIPSConfig, lpips
from mwmjax.planning.cem import CEMConfig, Planner, cem_plan, initial_distribution, plan_deltas
from mwmjax.planning.rollout import (
    REL_T_SCALE,
    action_bounds,
    candidate_keys,
    decode_frames,
    model_image_hw,
    plan_path,
    rollout,
    rollout_jit,
    rollout_time,
    rollout_time_jit,
    sample_rows,
    score_rollouts,
    stride_actions,
)
from mwmjax.planning.scorers import FunctionScorer, LPIPSScorer, PixelScorer, PoseScorer, as_scorer, default_scorer
from mwmjax.sim.robot import world_displacement

from models import random_lpips

S1 = SamplerConfig("ddim", 2)  # NWM respacing "2": steps 999 and 0 ("1" would be step 0 only)




# ============================================================================ samplers and rollouts
def _linear_denoiser(x, t):
    scale = 0.3 + 0.001 * t.astype(jnp.float32)[:, None, None, None]
    return jnp.concatenate([scale * x, jnp.tanh(x)], axis=-1)  # eps and a learned-variance channel


@pytest.mark.parametrize("sampler", [SamplerConfig("ddim", 5), SamplerConfig("ddim", 4, 0.5), SamplerConfig("ddpm", 6)])
def test_sample_rows_equals_diffusion_samplers(sampler):
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    shape = (2, 2, 3)
    s = sampler.schedule()
    got = sample_rows(_linear_denoiser, sampler, keys, shape)
    x_T = D.row_normals(keys, 0, shape)
    noise = jnp.stack([D.row_normals(keys, 1 + j, shape) for j in range(s.num_steps)])
    if sampler.kind == "ddim":
        want = D.ddim_sample(_linear_denoiser, s, x_T, eta=sampler.eta, noise=noise)
    else:
        want = D.ddpm_sample(_linear_denoiser, s, x_T, noise=noise)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)


@dataclasses.dataclass(frozen=True)
class _Cfg:
    context_size: int = 4


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class LinearModel:
    """A stand-in world model whose denoiser is a cheap function of x, the context, the action
    and rel_t: rollouts are model-agnostic, and this compiles in a fraction of a CDiT's time."""

    w: jax.Array
    cfg = _Cfg()

    def tree_flatten(self):
        return (self.w,), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)

    def denoiser(self, x_cond, y, rel_t):
        cond = 0.5 * jnp.mean(x_cond, axis=1) + (y @ self.w + 10 * rel_t)[:, None, None, None]
        return lambda x, t: jnp.concatenate([0.3 * x + cond, jnp.zeros_like(x)], axis=-1)


LIN = LinearModel(jnp.array([0.5, -0.3, 0.2]))


@jax.jit
def _by_hand(wm, ctx, acts, rel, keys):
    """Predict, append, drop the oldest — a Python loop over steps, for comparison."""
    c, out = ctx, []
    for j in range(acts.shape[1]):
        sk = jax.vmap(lambda k: jax.random.fold_in(k, j))(keys)
        z = sample_rows(wm.denoiser(c, acts[:, j], rel[:, j]), S1, sk, ctx.shape[2:])
        out.append(z)
        c = jnp.concatenate([c[:, 1:], z[:, None]], axis=1)
    return jnp.stack(out, 1)


@functools.partial(jax.jit, static_argnames=("horizons",))
def _time_by_hand(wm, ctx, deltas, keys, horizons):
    out = []
    for j, h in enumerate(horizons):
        sk = jax.vmap(lambda k: jax.random.fold_in(k, j))(keys)
        y = jnp.sum(deltas[:, :h], axis=1)
        out.append(sample_rows(wm.denoiser(ctx, y, jnp.full((ctx.shape[0],), h / 128)), S1, sk, ctx.shape[2:]))
    return jnp.stack(out, 1)


@jax.jit
def _rollout(wm, ctx, acts, rel, keys, n_active):
    return rollout(wm, ctx, acts, rel, keys, S1, n_active=n_active)


def test_rollout_slides_the_context_and_masks_inactive_steps(ctx):
    acts = jnp.asarray(np.random.default_rng(1).uniform(-0.5, 0.5, (2, 3, 3)), jnp.float32)
    rel = jnp.broadcast_to(jnp.array([1, 2, 4], jnp.float32) / 128, (2, 3))
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    full = jnp.array([3, 3])
    got = _rollout(LIN, ctx, acts, rel, keys, full)
    np.testing.assert_allclose(np.asarray(got), np.asarray(_by_hand(LIN, ctx, acts, rel, keys)), rtol=1e-5, atol=1e-5)
    # n_active: row 0 stops after one step (its frame is held), row 1 runs all three.
    part = _rollout(LIN, ctx, acts, rel, keys, jnp.array([1, 3]))
    np.testing.assert_allclose(np.asarray(part[0]), np.asarray(jnp.broadcast_to(got[0, :1], got[0].shape)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(part[1]), np.asarray(got[1]), rtol=1e-5, atol=1e-5)
    # one key is split into the rows' keys
    one = _rollout(LIN, ctx, acts, rel, jax.random.PRNGKey(2), full)
    np.testing.assert_array_equal(np.asarray(one), np.asarray(got))


def test_rollout_time_jumps_to_each_horizon(ctx):
    deltas = jnp.asarray(np.random.default_rng(3).uniform(-0.3, 0.3, (2, 8, 3)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    got = rollout_time_jit(LIN, ctx, deltas, keys, horizons=(1, 4, 8), sampler=S1)
    assert got.shape == (2, 3, 8, 8, 12)
    want = _time_by_hand(LIN, ctx, deltas, keys, (1, 4, 8))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    with pytest.raises(MWMError, match="horizons"):
        rollout_time(LIN, ctx, deltas, (9,), keys, S1)


def test_stride_actions_and_errors(wm, ctx):
    d = jnp.arange(2 * 8 * 3, dtype=jnp.float32).reshape(2, 8, 3)
    s = stride_actions(d, 4)
    np.testing.assert_array_equal(np.asarray(s), np.asarray(d).reshape(2, 2, 4, 3).sum(2))
    with pytest.raises(MWMError, match="strides"):
        stride_actions(d, 3)
    with pytest.raises(MWMError, match="takes 4 context frames, got 3"):
        rollout(wm, ctx[:, :3], d[:, :1], 0.0, jax.random.PRNGKey(0), S1)
    with pytest.raises(MWMError, match="context must be"):
        rollout(wm, ctx, d[:, :1], 0.0, jax.random.PRNGKey(0), S1, context="pixels")


def test_model_image_size(wm):
    assert model_image_hw(wm) == (32, 32)


# ============================================================================ CEM parameterisation
def test_plan_deltas_and_path_match_nwm_fixture(fixtures):
    d = np.load(fixtures / "actions_nwm.npz")
    amin, amax = tuple(d["action_min"]), tuple(d["action_max"])
    deltas = plan_deltas(jnp.asarray(d["cem_samples"]), 8, None, amin, amax)
    np.testing.assert_allclose(np.asarray(deltas), d["cem_deltas"], rtol=1e-5, atol=1e-5)
    pos, yaw = plan_path(deltas, None, amin, amax)
    np.testing.assert_allclose(np.asarray(pos), d["cem_pred_actions"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(yaw), d["cem_pred_yaw"], rtol=1e-5, atol=1e-5)
    # A full horizon n = L is exactly cem_deltas.
    full = plan_deltas(jnp.asarray(d["cem_samples"]), 8, jnp.full((5,), 8), amin, amax)
    np.testing.assert_array_equal(np.asarray(full), np.asarray(deltas))


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 6), st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-0.9, 0.9))
@example(1, -0.5, -2.220446049250313e-16, 0.0)  # a heading on the ±π cut
def test_shorter_horizon_laws(n, dx, dy, fy):
    """With n active steps: n equal unnormalised moves, the final-yaw term on step n−1, nothing
    after, positions held, and the summed yaw = heading + fy·π (as angles: a heading of ±π is one
    direction, and a move (−0.5, −2e-16) rounds to either side of it in float32)."""
    sample = jnp.array([[dx, dy, fy]], jnp.float32)
    d = plan_deltas(sample, 6, jnp.array([n]))
    pos, yaw = plan_path(d, jnp.array([n]))
    step = np.asarray(A.unnormalize_data(np.array([dx, dy], np.float64)))
    want = np.arange(1, 7)[:, None] * step[None] * 1.0
    want[n:] = want[n - 1]
    np.testing.assert_allclose(np.asarray(pos[0]), want, rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(d[0, n:]) == 0)
    off = float(yaw[0]) - (math.atan2(step[1], step[0]) + fy * math.pi)
    assert abs(math.remainder(off, 2 * math.pi)) < 1e-5, off


# ============================================================================ CEM
TARGET = np.array([[3.0, 1.0, 0.6], [2.0, -1.5, -0.4]], np.float32)  # spacing units, radians
CONVERGE = CEMConfig(num_samples=48, topk=8, iterations=6, repeats=1, len_traj=4, sampler=S1,
                     mu=(-0.0667, 0.0, 0.0), scale=(0.2, 0.2, 0.2), final_rollout=False)


@pytest.fixture(scope="module")
def converged(wm, ctx):
    with TraceCounter() as traces:
        r = cem_plan(wm, ctx, TARGET, jax.random.PRNGKey(0), CONVERGE, PoseScorer(yaw_weight=1.0))
    return r, traces["cem_core"]


def test_cem_converges_to_a_known_optimum(converged):
    r, traces = converged
    assert traces == 1
    final = np.asarray(r.positions[:, -1])
    assert np.all(np.linalg.norm(final - TARGET[:, :2], axis=-1) < 0.2), final
    yaw_err = np.abs(np.arctan2(np.sin(np.asarray(r.yaw) - TARGET[:, 2]), np.cos(np.asarray(r.yaw) - TARGET[:, 2])))
    assert np.all(yaw_err < 0.15), yaw_err
    # The optimum is 0, and the search improves on the first iteration.
    hist = np.asarray(r.history_best)
    assert hist.shape == (2, 6) and np.all(hist[:, -1] > hist[:, 0]) and np.all(hist <= 0)
    assert np.all(np.asarray(r.best_score) > -0.35) and np.all(np.isnan(np.asarray(r.score)))
    # refit="samples": mu/std are the elites' mean and unbiased std.
    elite = np.take_along_axis(np.asarray(r.samples), np.asarray(r.elite)[..., None], axis=1)
    np.testing.assert_allclose(np.asarray(r.mu), elite.mean(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.std), elite.std(1, ddof=1), rtol=1e-4, atol=1e-6)
    # The elites are the top-k of the aggregated scores.
    sc = np.asarray(r.scores)
    np.testing.assert_allclose(np.sort(sc, 1)[:, ::-1][:, :8], np.take_along_axis(sc, np.asarray(r.elite), 1), rtol=1e-6)


def test_cem_second_call_with_new_inputs_does_not_recompile(wm, ctx, converged):
    r0, _ = converged
    target = TARGET[::-1].copy()
    with TraceCounter() as traces:
        r = cem_plan(wm, ctx * 0.5, target, jax.random.PRNGKey(1), CONVERGE, PoseScorer(yaw_weight=1.0),
                       mu=(-0.1, 0.05, 0.0), n_steps=jnp.array([4, 3]))
    assert traces["cem_core"] == 0
    assert not np.allclose(np.asarray(r.positions), np.asarray(r0.positions))
    # Episode 1 had 3 steps: its last waypoint is held and its 4th delta is zero.
    np.testing.assert_array_equal(np.asarray(r.positions[1, 3]), np.asarray(r.positions[1, 2]))
    assert np.all(np.asarray(r.deltas[1, 3]) == 0)
    assert np.linalg.norm(np.asarray(r.positions[:, -1]) - target[:, :2], axis=-1).max() < 0.3


def test_cem_chunking_does_not_change_candidates_and_nwm_refit(wm, ctx, converged):
    r0, _ = converged
    cfg = dataclasses.replace(CONVERGE, chunk=5, refit="nwm")
    r = cem_plan(wm, ctx, TARGET, jax.random.PRNGKey(0), cfg, PoseScorer(yaw_weight=1.0))
    # Iteration 0 samples the same candidates with the same keys: same scores whatever the chunking.
    np.testing.assert_allclose(np.asarray(r.history_best[:, 0]), np.asarray(r0.history_best[:, 0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.history_elite[:, 0]), np.asarray(r0.history_elite[:, 0]), rtol=1e-5, atol=1e-6)
    # NWM's refit: mean/std of the elites' last-step deltas (the yaw one is sample·π).
    last = np.asarray(plan_deltas(r.samples.reshape(-1, 3), 4))[:, -1].reshape(2, -1, 3)
    elite = np.take_along_axis(last, np.asarray(r.elite)[..., None], axis=1)
    np.testing.assert_allclose(np.asarray(r.mu), elite.mean(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.mu[:, 2]),
                               np.take_along_axis(np.asarray(r.samples[..., 2]), np.asarray(r.elite), 1).mean(1) * math.pi,
                               rtol=1e-5, atol=1e-6)


def test_cem_lpips_score_is_minus_lpips_of_the_decoded_terminal_frame(wm, ctx):
    """Goal latents (goal_kind="latent") are decoded and clipped; every candidate's aggregated
    score is the best over its repeats of −LPIPS(clip(decode(terminal)), goal)."""
    lp = random_lpips()
    goal_lat = jnp.asarray(np.random.default_rng(4).uniform(-1.5, 1.5, (2, 8, 8, 12)), jnp.float32)
    cfg = CEMConfig(num_samples=6, topk=2, iterations=1, repeats=2, aggregate="best", len_traj=2, sampler=S1,
                    keep_latents=True, final_rollout=False)
    r = cem_plan(wm, ctx, goal_lat, jax.random.PRNGKey(5), cfg, LPIPSScorer(lp), goal_kind="latent")
    assert r.latents.shape == (2, 2, 6, 8, 8, 12)
    goal = jnp.clip(wm.decode(goal_lat), -1, 1)
    imgs = jnp.clip(wm.decode(r.latents.reshape(-1, 8, 8, 12)), -1, 1)
    d = np.asarray(jax.jit(lambda a, b: lpips(lp, LPIPSConfig(), a, b))(imgs, jnp.repeat(goal, 12, axis=0)))
    np.testing.assert_allclose(np.asarray(r.scores), (-d.reshape(2, 2, 6)).max(axis=1), rtol=1e-4, atol=1e-5)
    # Candidates differ (different actions and draws), and the elites are the best of them.
    assert np.ptp(np.asarray(r.scores), axis=1).min() > 0


def test_final_rollout_scores_its_own_terminal_frame(wm, ctx):
    """The returned plan is rolled out once more; its score is the scorer's on that terminal."""
    goal = jnp.asarray(np.random.default_rng(8).uniform(-1, 1, (2, 32, 32, 3)), jnp.float32)
    # The configuration test_evaluate plans with (same shapes: the compilation is shared).
    cfg = CEMConfig(num_samples=8, topk=3, iterations=1, repeats=2, len_traj=4, sampler=S1, keep_latents=True)
    r = cem_plan(wm, ctx, goal, jax.random.PRNGKey(9), cfg, PixelScorer())
    img = jnp.clip(wm.decode(r.terminal), -1, 1)
    np.testing.assert_allclose(np.asarray(r.score), -np.mean(np.abs(np.asarray(img - goal)), axis=(1, 2, 3)), rtol=1e-5)
    # The plan is the refit mean's: its waypoints are the mean sample's.
    want, _ = plan_path(plan_deltas(r.mu, 4))
    np.testing.assert_allclose(np.asarray(r.positions), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_function_scorer_and_config_errors(wm, ctx):
    fn = lambda lat, img, pos, yaw, goal: -jnp.abs(pos[:, -1, 1] - goal[:, 0])  # noqa: E731
    fn.needs_image = False
    sc = as_scorer(fn)
    assert isinstance(sc, FunctionScorer) and not sc.needs_image
    with pytest.raises(MWMError, match="topk"):
        CEMConfig(num_samples=4, topk=5)
    with pytest.raises(MWMError, match="aggregate"):
        CEMConfig(aggregate="max")
    with pytest.raises(MWMError, match="n_steps"):
        cem_plan(wm, ctx, TARGET, jax.random.PRNGKey(0), CONVERGE, PoseScorer(), n_steps=jnp.array([0, 4]))
    with pytest.raises(MWMError, match="cem_mu"):
        cem_plan(wm.replace(dataset="go_stanford"), ctx, TARGET, jax.random.PRNGKey(0),
                 dataclasses.replace(CONVERGE, mu=None, scale=None), PoseScorer())


def test_initial_distribution_prefers_arguments_then_config_then_dataset(wm):
    """(E, 3) float32 mean and std: explicit mu/scale win over CEMConfig's, which win over the
    dataset spec's cem_mu / cem_var_scale; a dataset without them (and no other source) for
    either one is a clear error."""
    spec = wm.spec
    cfg = CEMConfig(mu=(0.1, 0.2, 0.3), scale=(0.4, 0.5, 0.6))
    for kw, want in (({}, (spec.cem_mu, spec.cem_var_scale)), ({"cfg": cfg}, (cfg.mu, cfg.scale)),
                     ({"cfg": cfg, "mu": (1.0, 2.0, 3.0), "scale": (4.0, 5.0, 6.0)}, ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))):
        c = kw.pop("cfg", CEMConfig())
        mu, std = initial_distribution(wm, c, 2, **kw)
        assert mu.shape == std.shape == (2, 3) and mu.dtype == std.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(mu), np.broadcast_to(want[0], (2, 3)), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(std), np.broadcast_to(want[1], (2, 3)), rtol=1e-6)
    for missing in ({"cem_mu": None}, {"cem_var_scale": None}):
        bare = wm.replace(spec=dataclasses.replace(spec, **missing))
        with pytest.raises(MWMError, match="cem_mu, cem_var_scale"):
            initial_distribution(bare, CEMConfig(), 2)


def test_planner_shares_the_compilation_and_checks_shapes(wm, ctx, converged):
    r0, _ = converged
    with TraceCounter() as traces:
        planner = Planner(wm, CONVERGE, PoseScorer(yaw_weight=1.0), ctx, jnp.asarray(TARGET))
        a = planner(wm, ctx, TARGET, jax.random.PRNGKey(0))
        b = planner(wm, ctx, TARGET[::-1].copy(), jax.random.PRNGKey(1))
    assert traces["cem_core"] == 0 and planner.compile_s > 0
    np.testing.assert_array_equal(np.asarray(a.positions), np.asarray(r0.positions))
    assert not np.allclose(np.asarray(a.positions), np.asarray(b.positions))
    with pytest.raises(MWMError, match="compiled for context"):
        planner(wm, ctx[:1], TARGET[:1], jax.random.PRNGKey(0))


# ============================================================================ executing a plan
angles = st.floats(-math.pi, math.pi)
coords = st.floats(-5, 5)


@settings(max_examples=40, deadline=None)
@given(coords, coords, angles, coords, coords, angles)
def test_action_to_lands_on_the_target(x, y, a, tx, ty, ta):
    """The robot's kinematics (new xy = xy + R(yaw)·(dx, dy), yaw + dyaw) applied to action_to."""
    pose, target = jnp.array([x, y, a]), jnp.array([tx, ty, ta])
    act = action_to(pose, target)
    new_xy = pose[:2] + world_displacement(pose, act)
    np.testing.assert_allclose(np.asarray(new_xy), [tx, ty], atol=1e-4)
    e = float(pose[2] + act[2] - ta)
    assert abs(math.atan2(math.sin(e), math.cos(e))) < 1e-4


@settings(max_examples=30, deadline=None)
@given(coords, coords, angles, st.floats(-0.6, 0.6), st.floats(-0.6, 0.6))
def test_plan_poses_to_world(x, y, a, dx, dy):
    # a step of (almost) zero length has no direction of travel to face
    assume(np.hypot(*A.unnormalize_data(np.array([dx, dy]))) > 1e-3)
    d = plan_deltas(jnp.array([[dx, dy, 0.0]]), 3)
    pos, _ = plan_path(d)
    local = plan_poses(pos, d, 0.25)
    w = np.asarray(to_world(jnp.array([x, y, a]), local[0]))
    c, s = math.cos(a), math.sin(a)
    p = np.asarray(pos[0]) * 0.25
    np.testing.assert_allclose(w[:, 0], x + c * p[:, 0] - s * p[:, 1], atol=1e-4)
    np.testing.assert_allclose(w[:, 1], y + s * p[:, 0] + c * p[:, 1], atol=1e-4)
    # Every waypoint faces the direction of travel (the heading of the repeated step).
    head = a + math.atan2(float(A.unnormalize_data(np.array([dx, dy]))[1]), float(A.unnormalize_data(np.array([dx, dy]))[0]))
    assert np.allclose(np.cos(w[:, 2]), math.cos(head), atol=1e-4) and np.allclose(np.sin(w[:, 2]), math.sin(head), atol=1e-4)


# ============================================================================ CEM branches
# One small config per branch (each config is one compilation); the goal images are random.
BRANCH = CEMConfig(num_samples=6, topk=2, iterations=1, repeats=3, aggregate="best", select="best", len_traj=2,
                   sampler=S1, keep_latents=True, final_rollout=False)


@pytest.fixture(scope="module")
def branch_goal():
    return jnp.asarray(np.random.default_rng(11).uniform(-1, 1, (2, 32, 32, 3)), jnp.float32)


@pytest.fixture(scope="module")
def best_and_mean(wm, ctx, branch_goal):
    key = jax.random.PRNGKey(21)
    best = cem_plan(wm, ctx, branch_goal, key, BRANCH, PixelScorer())
    mean = cem_plan(wm, ctx, branch_goal, key, dataclasses.replace(BRANCH, aggregate="mean", select="mean"),
                    PixelScorer())
    return best, mean


def _raw_scores(wm, latents, goal):
    """Per-repeat PixelScorer scores of kept terminal latents (E, R, S, h, w, c) -> (E, R, S)."""
    e, r, s = latents.shape[:3]
    img = np.asarray(jnp.clip(wm.decode(latents.reshape((-1,) + latents.shape[3:])), -1, 1)).reshape(e, r, s, -1)
    return -np.mean(np.abs(img - np.asarray(goal).reshape(e, 1, 1, -1)), axis=-1)


def test_cem_repeats_draw_independent_noise(best_and_mean):
    """The R repeats of one candidate (same actions) are rolled out from different noise: their
    terminal frames all differ, so "best of 3" is not "best of 1"."""
    lat = np.asarray(best_and_mean[0].latents)  # (E, R, S, h, w, c)
    for a in range(3):
        for b in range(a + 1, 3):
            gap = np.abs(lat[:, a] - lat[:, b]).reshape(2, 6, -1).max(-1)
            assert gap.min() > 1e-2, (a, b, gap)


def test_cem_samples_come_from_their_own_key_stream(wm, best_and_mean):
    """Iteration i of episode e samples mu + std·normal(fold_in(fold_in(k_e, i), 0)), a stream
    apart from its rollouts' keys (fold_in(·, 1), `candidate_keys`): here iteration 0 from the
    initial distribution."""
    best = best_and_mean[0]
    keys = jax.random.split(jax.random.PRNGKey(21), 2)
    mu, std = initial_distribution(wm, BRANCH, 2)
    for e in range(2):
        z = D.normal(jax.random.fold_in(jax.random.fold_in(keys[e], 0), 0), (BRANCH.num_samples, 3))
        np.testing.assert_allclose(np.asarray(best.samples[e]), np.asarray(mu[e] + std[e] * z), rtol=1e-6, atol=1e-7)


def test_cem_history_is_each_iterations_best_and_elite_mean(best_and_mean):
    """history_best / history_elite (E, I): the best candidate score and the mean of the top-K
    scores of each iteration (here the one iteration whose scores come back); best_score (E,) is
    each episode's own best, best_sample its candidate; without a final rollout (BRANCH) the
    terminal is zeros and the score NaN."""
    for r in best_and_mean:
        scores = np.sort(np.asarray(r.scores), axis=1)[:, ::-1]
        np.testing.assert_allclose(np.asarray(r.best_score), scores[:, 0], rtol=1e-6)
        best = np.argmax(np.asarray(r.scores), axis=1)
        np.testing.assert_array_equal(np.asarray(r.best_sample), np.asarray(r.samples)[np.arange(2), best])
        assert r.terminal.shape == (2, 8, 8, 12) and not np.asarray(r.terminal).any()
        assert r.score.shape == (2,) and np.isnan(np.asarray(r.score)).all()
        np.testing.assert_allclose(np.asarray(r.history_best[:, -1]), scores[:, 0], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(r.history_elite[:, -1]), scores[:, :BRANCH.topk].mean(1), rtol=1e-6)


def test_cem_aggregate_best_and_mean_over_repeats(wm, best_and_mean, branch_goal):
    """Same key, same candidates: "best" is the max over repeats of the raw scores, "mean" their
    mean, so best >= mean everywhere and > wherever the repeats differ."""
    best, mean = best_and_mean
    np.testing.assert_array_equal(np.asarray(best.samples), np.asarray(mean.samples))
    np.testing.assert_allclose(np.asarray(best.latents), np.asarray(mean.latents), rtol=1e-6, atol=1e-6)
    raw = _raw_scores(wm, np.asarray(best.latents), branch_goal)
    np.testing.assert_allclose(np.asarray(best.scores), raw.max(axis=1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(mean.scores), raw.mean(axis=1), rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(best.scores) > np.asarray(mean.scores) + 1e-5)


def test_cem_select_best_and_mean(best_and_mean):
    """select="best" returns the last iteration's best candidate; select="mean" the refit mean."""
    best, mean = best_and_mean
    i = np.argmax(np.asarray(best.scores), axis=1)
    np.testing.assert_array_equal(np.asarray(best.best_sample), np.asarray(best.samples)[np.arange(2), i])
    np.testing.assert_array_equal(np.asarray(best.best_score), np.asarray(best.scores).max(axis=1))
    want = np.asarray(plan_deltas(best.best_sample, 2))
    np.testing.assert_allclose(np.asarray(best.deltas), want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(mean.deltas), np.asarray(plan_deltas(mean.mu, 2)), rtol=1e-6, atol=1e-7)
    assert not np.allclose(np.asarray(best.deltas), np.asarray(mean.deltas))


@jax.jit
def _pixel_by_hand(wm, ctx, acts, rel, keys):
    c, out = ctx, []
    for j in range(acts.shape[1]):
        sk = jax.vmap(lambda k: jax.random.fold_in(k, j))(keys)
        z = sample_rows(wm.denoiser(c, acts[:, j], rel[:, j]), S1, sk, ctx.shape[2:])
        out.append(z)
        c = jnp.concatenate([c[:, 1:], wm.encode(jnp.clip(wm.decode(z), -1, 1))[:, None]], axis=1)
    return jnp.stack(out, 1)


def test_rollout_pixel_context_is_the_clipped_decode_re_encoded(wm, ctx):
    """context="pixel" pushes encode(clip(decode(z))) into the window; "latent" pushes z."""
    acts = jnp.asarray(np.random.default_rng(12).uniform(-0.5, 0.5, (2, 3, 3)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(13), 2)
    rel = jnp.full((2, 3), 1 / 128, jnp.float32)
    got = rollout_jit(wm, ctx, acts, rel, keys, sampler=S1, context="pixel")
    latent = rollout_jit(wm, ctx, acts, rel, keys, sampler=S1, context="latent")
    want = _pixel_by_hand(wm, ctx, acts, rel, keys)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(latent).max()) > 1.5  # predictions leave [−1, 1], so the clip matters ...
    assert not np.allclose(np.asarray(got[:, 1:]), np.asarray(latent[:, 1:]), atol=1e-3)  # ... from step 2 on
    np.testing.assert_allclose(np.asarray(got[:, 0]), np.asarray(latent[:, 0]), rtol=1e-6)  # not before


def test_cem_context_mode_reaches_the_rollouts(wm, ctx, branch_goal, best_and_mean):
    """With context="pixel" the same candidates and keys give different terminal (second-step)
    frames (the rollout test above shows what the pixel context is)."""
    best, _ = best_and_mean
    pix = cem_plan(wm, ctx, branch_goal, jax.random.PRNGKey(21), dataclasses.replace(BRANCH, context="pixel"),
                   PixelScorer())
    np.testing.assert_array_equal(np.asarray(pix.samples), np.asarray(best.samples))
    assert not np.allclose(np.asarray(pix.latents), np.asarray(best.latents), atol=1e-3)


# action bounds other than the built-in world's (its dx range is not its dy range either way)
OTHER_BOUNDS = ((-1.0, -3.0), (2.0, 1.5))


@pytest.mark.parametrize("bounds", ["model", pytest.param("other", marks=pytest.mark.long)])
def test_cem_nwm_refit_at_a_shortened_horizon(wm, ctx, converged, bounds):
    """refit="nwm" with n < L active steps refits to the elites' deltas at step n − 1 (the last
    active one; the steps after it are zero), yaw = heading + sample·π; the candidates' deltas,
    the plan and its path use the model's action bounds (also with bounds of another dataset)."""
    if bounds == "other":
        wm = wm.replace(spec=dataclasses.replace(wm.spec, action_min=OTHER_BOUNDS[0], action_max=OTHER_BOUNDS[1]))
    cfg = dataclasses.replace(CONVERGE, chunk=5, refit="nwm")  # the chunking test's compilation
    n = np.array([2, 3])
    r = cem_plan(wm, ctx, TARGET, jax.random.PRNGKey(4), cfg, PoseScorer(yaw_weight=1.0), n_steps=jnp.asarray(n))
    samples = np.asarray(r.samples)
    d = np.asarray(plan_deltas(samples.reshape(-1, 3), 4, np.repeat(n, 48), *action_bounds(wm))).reshape(2, 48, 4, 3)
    last = d[np.arange(2), :, n - 1]  # (E, S, 3)
    elite = np.take_along_axis(last, np.asarray(r.elite)[..., None], axis=1)
    np.testing.assert_allclose(np.asarray(r.mu), elite.mean(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.std), elite.std(1, ddof=1), rtol=1e-4, atol=1e-6)
    assert np.all(np.abs(np.asarray(r.mu[:, :2])) > 1e-3)  # not the zero deltas after the horizon
    # the last active step carries the candidates' final-yaw term, so the yaw is still searched
    assert np.all(np.asarray(r.std[:, 2]) > 1e-3)
    assert np.all(np.asarray(r.deltas)[0, 2:] == 0) and np.all(np.asarray(r.deltas)[1, 3:] == 0)
    chosen = r.mu if cfg.select == "mean" else r.best_sample
    np.testing.assert_allclose(np.asarray(r.deltas), np.asarray(plan_deltas(chosen, 4, jnp.asarray(n), *action_bounds(wm))),
                               rtol=1e-6, atol=1e-6)
    held, _ = plan_path(r.deltas, jnp.asarray(n), *action_bounds(wm))  # the plan's path stops at step n − 1
    np.testing.assert_allclose(np.asarray(r.positions), np.asarray(held), rtol=1e-6, atol=1e-6)
    assert np.all(np.asarray(r.positions)[0, 2:] == np.asarray(r.positions)[0, 1])
    # the candidates were scored at the pose their n active steps reach (positions held after it)
    pos, yaw = plan_path(jnp.asarray(d.reshape(-1, 4, 3)), jnp.asarray(np.repeat(n, 48)), *action_bounds(wm))
    want = PoseScorer(yaw_weight=1.0)(None, None, pos, yaw, jnp.asarray(np.repeat(TARGET, 48, axis=0)))
    np.testing.assert_allclose(np.asarray(r.scores), np.asarray(want).reshape(2, 48), rtol=1e-5, atol=1e-5)


def test_plan_deltas_and_path_use_the_action_bounds_given():
    """The yaw of a step is the heading of its unnormalised (dx, dy), so it depends on the bounds:
    plan_deltas passes the ones given to cem_deltas, at the full and at a shorter horizon, and
    plan_path to get_action."""
    samples = jnp.asarray([[0.5, 0.3, 0.1], [-0.2, 0.6, -0.3]], jnp.float32)
    want = np.asarray(A.cem_deltas(samples, 4, *OTHER_BOUNDS))
    assert not np.allclose(want, np.asarray(A.cem_deltas(samples, 4)))  # the bounds matter here
    np.testing.assert_allclose(np.asarray(plan_deltas(samples, 4, None, *OTHER_BOUNDS)), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(plan_deltas(samples, 4, jnp.asarray([4, 4]), *OTHER_BOUNDS)), want,
                               rtol=1e-6, atol=1e-7)
    # plan_path unnormalises the positions with them too
    pos, yaw = A.get_action(want, *OTHER_BOUNDS)
    assert not np.allclose(np.asarray(pos), np.asarray(A.get_action(want)[0]))
    for n in (None, jnp.asarray([4, 4])):
        got_pos, got_yaw = plan_path(jnp.asarray(want), n, *OTHER_BOUNDS)
        np.testing.assert_allclose(np.asarray(got_pos), np.asarray(pos), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(got_yaw), np.asarray(yaw), rtol=1e-6, atol=1e-7)


def test_candidate_keys_follow_their_documented_derivation():
    """(E, R, N) rollout keys: row r·N + n of split(fold_in(k_e, 1), R·N), for any E (here 3)."""
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    got = np.asarray(candidate_keys(keys, 2, 4))
    assert got.shape == (3, 2, 4) + keys.shape[1:]
    for e in range(3):
        rows = np.asarray(jax.random.split(jax.random.fold_in(keys[e], 1), 8))
        np.testing.assert_array_equal(got[e].reshape(rows.shape), rows)


def test_score_rollouts_scores_each_rows_rollout_whatever_the_chunk(wm, ctx):
    """score_rollouts runs row (e, r, n) as `rollout` of its own deltas for its n_steps active
    steps, with its own key and the given sampler, and hands the scorer that terminal latent, its
    decoded frame and the pose `plan_path` gives; in chunks (the last one padded) it returns the
    scores and terminal latents of one call over all rows."""
    e, n, r, lt = 2, 3, 2, 2
    deltas = jax.random.uniform(jax.random.PRNGKey(0), (e, n, lt, 3), minval=-0.5, maxval=0.5)
    n_steps = jnp.asarray([[2, 1, 2], [1, 2, 1]], jnp.int32)
    keys = candidate_keys(jax.random.split(jax.random.PRNGKey(1), e), r, n)
    def fn(latents, images, positions, yaw, goal):  # every argument reaches the score
        return (-jnp.mean(jnp.abs(images - goal), axis=(1, 2, 3)) + 1e-3 * jnp.mean(latents, axis=(1, 2, 3))
                + 0.1 * positions[:, -1, 0] - 0.2 * positions[:, -1, 1] + 0.05 * yaw)

    scorer = FunctionScorer(fn)
    goal = decode_frames(wm, ctx[:, -1])
    run = functools.partial(score_rollouts, wm, ctx, goal, deltas, n_steps, keys, scorer, S1, keep_latents=True)
    whole, chunked = run(chunk=0), run(chunk=5)  # 12 rows: chunks of 5, 5 and 2 + 3 padding
    assert whole[1].shape == (e, r, n) + ctx.shape[2:]
    # the tiny random model's latents reach O(200): float32 rounding of a differently blocked batch
    # is ~1e-5 there, so the absolute tolerance is 1e-4
    for a, b in zip(whole, chunked):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-4)
    rows = lambda a: jnp.broadcast_to(a[:, None], (e, r) + a.shape[1:]).reshape((e * r * n,) + a.shape[2:])  # noqa: E731
    term = rollout(wm, jnp.repeat(ctx, r * n, axis=0), rows(deltas), 1.0 / REL_T_SCALE,
                   keys.reshape((e * r * n,) + keys.shape[3:]), S1, return_all=False, n_active=rows(n_steps))
    np.testing.assert_allclose(np.asarray(whole[1]).reshape(term.shape), np.asarray(term), rtol=1e-5, atol=1e-4)
    pos, yaw = plan_path(rows(deltas), rows(n_steps), *action_bounds(wm))
    want = fn(term, decode_frames(wm, term), pos, yaw, jnp.repeat(goal, r * n, axis=0))
    np.testing.assert_allclose(np.asarray(whole[0]).reshape(-1), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_cem_permuting_episodes_permutes_the_plans(wm, ctx, converged):
    """Each episode's plan depends only on its own context, goal and key: swapping the episodes
    (with their keys) swaps the results; one key equals the E keys it splits into."""
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    r0, _ = converged
    same = cem_plan(wm, ctx, TARGET, keys, CONVERGE, PoseScorer(yaw_weight=1.0))
    np.testing.assert_array_equal(np.asarray(same.positions), np.asarray(r0.positions))
    swapped = cem_plan(wm, ctx[::-1], TARGET[::-1].copy(), keys[::-1], CONVERGE, PoseScorer(yaw_weight=1.0))
    for name in ("deltas", "positions", "mu", "std", "samples", "scores", "history_best"):
        np.testing.assert_allclose(np.asarray(getattr(swapped, name)), np.asarray(getattr(r0, name))[::-1],
                                   rtol=1e-5, atol=1e-6, err_msg=name)
    with pytest.raises(MWMError, match="3 episode keys for 2 episodes"):
        cem_plan(wm, ctx, TARGET, jax.random.split(jax.random.PRNGKey(0), 3), CONVERGE, PoseScorer())


def test_default_scorer_reads_the_cached_weights_once_per_file_version(tmp_path, monkeypatch):
    """cem_plan(..., scorer=None) builds the default scorer on every call: the weights file is read
    once, again only when it changes, and a missing file still gets the fetch hint."""
    import os

    from mwmjax import lpips as L
    from mwmjax.cache import lpips_weights_path

    monkeypatch.setenv("MWM_HOME", str(tmp_path))
    with pytest.raises(MWMError, match="weights fetch lpips"):
        default_scorer()
    reads = []

    def spy(net, path=None):
        reads.append(path)
        return {"w": len(reads)}, LPIPSConfig()

    monkeypatch.setattr(L, "load_lpips", spy)
    f = lpips_weights_path("alex")
    f.parent.mkdir(parents=True)
    f.write_bytes(b"v1")
    a, b = default_scorer(), default_scorer()
    assert reads == [str(f)] and a.params is b.params
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    assert default_scorer().params == {"w": 2} and len(reads) == 2
