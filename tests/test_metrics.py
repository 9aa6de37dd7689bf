"""Trajectory, navigation, image and Fréchet-distance metrics of mwmjax.metrics."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwmjax import metrics as M
from mwmjax.errors import MWMError


# ============================================================================ trajectories
@pytest.fixture(scope="module")
def traj_fx(fixtures):
    return dict(np.load(fixtures / "traj_metrics_evo.npz"))


def test_ate_rpe_match_evo_fixture(traj_fx):
    d = traj_fx
    np.testing.assert_allclose(M.ate(d["gt"], d["pred"]), d["ate"], rtol=0, atol=1e-6)
    trans, rot = M.rpe(d["gt"], d["pred"], delta=1)
    np.testing.assert_allclose(trans, d["rpe_trans"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(rot, d["rpe_rot"], rtol=0, atol=1e-6)
    # unbatched, xyz with z = 0, and zero yaws all give the same numbers
    assert M.ate(d["gt"][2], d["pred"][2]) == pytest.approx(d["ate"][2], abs=1e-12)
    z = np.zeros(d["gt"].shape[:-1] + (1,))
    xyz = lambda a: np.concatenate([a, z], -1)
    np.testing.assert_allclose(M.rpe(xyz(d["gt"]), xyz(d["pred"]))[0], d["rpe_trans"], atol=1e-12)
    yaw0 = np.zeros(d["gt"].shape[:-1])
    t2, r2 = M.rpe(d["gt"], d["pred"], gt_yaw=yaw0, pred_yaw=yaw0)
    np.testing.assert_allclose(t2, d["rpe_trans"], atol=1e-12)
    np.testing.assert_allclose(r2, 0.0, atol=1e-12)


def _rpe_loop(g, p, gy, py, pairs):
    """Straight SE(2)-as-SE(3) matrix products, as evo writes RPE."""
    def pose(xy, yaw):
        m = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 3] = xy
        return m
    te, re = [], []
    for i, j in pairs:
        q = np.linalg.inv(pose(g[i], gy[i])) @ pose(g[j], gy[j])
        r = np.linalg.inv(pose(p[i], py[i])) @ pose(p[j], py[j])
        e = np.linalg.inv(q) @ r
        te.append(np.linalg.norm(e[:3, 3]))
        re.append(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))))
    return np.sqrt(np.mean(np.square(te))), np.sqrt(np.mean(np.square(re)))


@pytest.mark.parametrize("delta,all_pairs", [(1, False), (2, False), (2, True), (3, True)])
def test_rpe_with_orientations_matches_matrix_definition(delta, all_pairs):
    rng = np.random.default_rng(delta + 10 * all_pairs)
    g, p = rng.normal(size=(9, 2)), rng.normal(size=(9, 2))
    gy, py = rng.uniform(-3, 3, 9), rng.uniform(-3, 3, 9)
    if all_pairs:
        pairs = [(i, i + delta) for i in range(9 - delta)]
    else:
        ids = list(range(0, 9, delta))
        pairs = list(zip(ids, ids[1:]))
    t, r = M.rpe(g, p, delta, all_pairs=all_pairs, gt_yaw=gy, pred_yaw=py)
    t_ref, r_ref = _rpe_loop(g, p, gy, py, pairs)
    assert float(t) == pytest.approx(t_ref, rel=1e-10)
    assert float(r) == pytest.approx(r_ref, rel=1e-8)


def test_rpe_is_zero_for_a_rigidly_moved_copy_but_ate_is_not():
    rng = np.random.default_rng(0)
    g, gy = rng.normal(size=(3, 8, 2)), rng.uniform(-3, 3, (3, 8))
    th = 0.7
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    p, py = g @ rot.T + np.array([2.0, -1.0]), gy + th
    t, r = M.rpe(g, p, gt_yaw=gy, pred_yaw=py)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)
    np.testing.assert_allclose(r, 0.0, atol=1e-6)
    assert np.all(M.ate(g, p) > 0.1)


def test_trajectory_errors_name_the_problem():
    with pytest.raises(MWMError, match="differ in shape"):
        M.ate(np.zeros((8, 2)), np.zeros((7, 2)))
    with pytest.raises(MWMError, match="xy"):
        M.ate(np.zeros((8, 4)), np.zeros((8, 4)))
    with pytest.raises(MWMError, match="more than delta"):
        M.rpe(np.zeros((2, 2)), np.zeros((2, 2)), delta=2)
    with pytest.raises(MWMError, match="both"):
        M.rpe(np.zeros((4, 2)), np.zeros((4, 2)), gt_yaw=np.zeros(4))


# ============================================================================ navigation
def test_success_rate_navigation_error():
    final = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0], [0.0, 2.5]])
    goal = np.zeros((4, 2))
    np.testing.assert_allclose(M.navigation_error(final, goal), [0, 5, 1, 2.5])
    assert M.success_rate(final, goal, 1.0) == 0.5  # the radius is inclusive
    assert M.success_rate(final, goal, 10.0) == 1.0


# ============================================================================ image metrics
def _ssim_numpy(a, b, data_range=1.0, k1=0.01, k2=0.03, size=11, sigma=1.5):
    """Wang et al. SSIM, float64, one window at a time (the definition written out)."""
    ax = np.arange(size) - (size - 1) / 2
    g = np.exp(-(ax ** 2) / (2 * sigma ** 2))
    w = np.outer(g, g) / np.sum(np.outer(g, g))
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    out = []
    for x, y in zip(a.astype(np.float64), b.astype(np.float64)):
        vals = []
        for ch in range(x.shape[-1]):
            for i in range(x.shape[0] - size + 1):
                for j in range(x.shape[1] - size + 1):
                    px, py = x[i:i + size, j:j + size, ch], y[i:i + size, j:j + size, ch]
                    mx, my = np.sum(w * px), np.sum(w * py)
                    vx, vy = np.sum(w * (px - mx) ** 2), np.sum(w * (py - my) ** 2)
                    cxy = np.sum(w * (px - mx) * (py - my))
                    vals.append((2 * mx * my + c1) * (2 * cxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2)))
        out.append(np.mean(vals))
    return np.array(out)


def test_ssim_matches_the_definition():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (2, 16, 14, 3))
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1)
    b[1] = rng.uniform(0, 1, b[1].shape)  # one similar pair, one unrelated pair
    got = np.asarray(M.ssim(a, b, input_range="[0,1]"))
    np.testing.assert_allclose(got, _ssim_numpy(a, b), rtol=0, atol=2e-6)
    # the same images in other ranges give the same value
    np.testing.assert_allclose(np.asarray(M.ssim(a * 2 - 1, b * 2 - 1)), got, atol=2e-6)
    np.testing.assert_allclose(np.asarray(M.ssim(a * 255, b * 255, input_range="[0,255]")), got, atol=2e-6)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_ssim_psnr_laws(seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, (2, 12, 13, 2)).astype(np.float32)
    b = rng.uniform(-1, 1, (2, 12, 13, 2)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(M.ssim(a, a)), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(M.ssim(a, b)), np.asarray(M.ssim(b, a)), atol=1e-6)
    assert np.all(np.asarray(M.ssim(a, b)) <= 1.0 + 1e-6)
    assert np.all(np.isinf(np.asarray(M.psnr(a, a))))
    np.testing.assert_allclose(np.asarray(M.psnr(a, b)), np.asarray(M.psnr(b, a)), rtol=1e-6)


def test_psnr_values_and_ranges():
    a = np.zeros((1, 4, 4, 3), np.float32)
    b = a + 0.1  # in [0, 1] units: error 0.1 -> 20 dB
    assert float(M.psnr(a, b, input_range="[0,1]")[0]) == pytest.approx(20.0, abs=1e-4)
    assert float(M.psnr(a * 2 - 1, b * 2 - 1)[0]) == pytest.approx(20.0, abs=1e-4)
    assert float(M.psnr(a * 255, b * 255, input_range="[0,255]")[0]) == pytest.approx(20.0, abs=1e-4)
    with pytest.raises(MWMError, match="input_range"):
        M.psnr(a, b, input_range="0..1")
    with pytest.raises(MWMError, match="11"):
        M.ssim(a, b)


def test_horizon_metrics():
    rng = np.random.default_rng(3)
    truth = rng.uniform(0, 255, (2, 5, 12, 12, 3)).astype(np.float32)
    pred = np.clip(truth + rng.normal(0, 20, truth.shape), 0, 255).astype(np.float32)
    seen = []

    def fake_lpips(a, b):
        seen.append((float(jnp.min(a)), float(jnp.max(a))))
        return jnp.mean(jnp.abs(a - b), axis=(1, 2, 3))

    out = M.horizon_metrics(pred, truth, [0, 2, 4], lpips_fn=fake_lpips, input_range="[0,255]")
    assert set(out) == {"psnr", "ssim", "lpips"} and list(out["psnr"]) == [0, 2, 4]
    for h in (0, 2, 4):
        assert out["psnr"][h] == pytest.approx(float(jnp.mean(M.psnr(pred[:, h], truth[:, h], input_range="[0,255]"))))
        assert out["ssim"][h] == pytest.approx(float(jnp.mean(M.ssim(pred[:, h], truth[:, h], input_range="[0,255]"))))
        want = np.mean(np.abs(pred[:, h] - truth[:, h])) / 255 * 2
        assert out["lpips"][h] == pytest.approx(want, rel=1e-5)
    assert all(-1.0 <= lo and hi <= 1.0 for lo, hi in seen)  # LPIPS gets [-1, 1] images
    assert "lpips" not in M.horizon_metrics(pred, truth, [1], input_range="[0,255]")
    with pytest.raises(MWMError, match="outside"):
        M.horizon_metrics(pred, truth, [5])


def test_dreamsim_is_a_structured_unavailable_result():
    r = M.dreamsim(np.zeros((1, 8, 8, 3)), np.zeros((1, 8, 8, 3)))
    assert r["dreamsim"] is None and "DreamSim" in r["reason"]


# ============================================================================ Fréchet distance
def test_frechet_matches_pytorch_fid_fixture(fixtures):
    d = np.load(fixtures / "fid_frechet.npz")
    mu1, s1 = M.feature_stats(d["feats1"])
    mu2, s2 = M.feature_stats(d["feats2"])
    np.testing.assert_array_equal(s1, np.cov(d["feats1"], rowvar=False))
    got = M.frechet_distance(mu1, s1, mu2, s2)
    assert got == pytest.approx(float(d["fid"]), rel=1e-10)


def test_frechet_laws():
    rng = np.random.default_rng(0)
    f1, f2 = rng.normal(size=(50, 6)), rng.normal(size=(40, 6)) * 1.5 + 0.3
    s1, s2 = M.feature_stats(f1), M.feature_stats(f2)
    assert M.frechet_distance(*s1, *s1) == pytest.approx(0.0, abs=1e-9)
    assert M.frechet_distance(*s1, *s2) == pytest.approx(M.frechet_distance(*s2, *s1), rel=1e-10)
    # commuting (diagonal) covariances: Σ (√a - √b)² + ‖Δμ‖²
    a, b = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.0])
    mu = np.array([1.0, 0.0, -2.0])
    want = np.sum((np.sqrt(a) - np.sqrt(b)) ** 2) + np.sum(mu ** 2)
    assert M.frechet_distance(mu, np.diag(a), np.zeros(3), np.diag(b)) == pytest.approx(want, rel=1e-12)
    # rank-deficient covariances (fewer samples than dimensions) stay finite
    few1, few2 = M.feature_stats(rng.normal(size=(5, 20))), M.feature_stats(rng.normal(size=(4, 20)))
    assert np.isfinite(M.frechet_distance(*few1, *few2))
    with pytest.raises(MWMError, match="symmetric"):
        M.frechet_distance(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros(2), np.eye(2))
    with pytest.raises(MWMError, match="N >= 2"):
        M.feature_stats(np.zeros((1, 4)))
