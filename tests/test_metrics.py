"""Trajectory, navigation, image and Fréchet/FID metrics of mwmjax.metrics."""

import math

import jax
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
def test_success_rate_navigation_error_and_wilson():
    final = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0], [0.0, 2.5]])
    goal = np.zeros((4, 2))
    np.testing.assert_allclose(M.navigation_error(final, goal), [0, 5, 1, 2.5])
    assert M.success_rate(final, goal, 1.0) == 0.5  # the radius is inclusive
    assert M.success_rate(final, goal, 10.0) == 1.0
    lo, hi = M.wilson_interval(8, 10)
    assert (lo, hi) == pytest.approx((0.4902, 0.9433), abs=1e-4)  # textbook value for 8/10
    assert M.wilson_interval(0, 5)[0] == 0.0 and M.wilson_interval(5, 5)[1] == pytest.approx(1.0)
    with pytest.raises(MWMError):
        M.wilson_interval(1, 0)
    with pytest.raises(MWMError):
        M.wilson_interval(6, 5)


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 500).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_contains_the_rate_and_narrows(sn):
    s, n = sn
    lo, hi = M.wilson_interval(s, n)
    assert 0.0 <= lo <= s / n <= hi <= 1.0
    lo4, hi4 = M.wilson_interval(4 * s, 4 * n)
    assert hi4 - lo4 < hi - lo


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


# ============================================================================ FID Inception
def _torchvision_fid_inception_convs():
    """pytorch-fid's Inception (torchvision Inception3 + FID blocks) written out independently:
    module name -> (out, in, kh, kw) of every BasicConv2d."""
    convs = {"Conv2d_1a_3x3": (32, 3, 3, 3), "Conv2d_2a_3x3": (32, 32, 3, 3), "Conv2d_2b_3x3": (64, 32, 3, 3),
             "Conv2d_3b_1x1": (80, 64, 1, 1), "Conv2d_4a_3x3": (192, 80, 3, 3)}
    for name, cin, pool in (("Mixed_5b", 192, 32), ("Mixed_5c", 256, 64), ("Mixed_5d", 288, 64)):
        convs.update({f"{name}.branch1x1": (64, cin, 1, 1), f"{name}.branch5x5_1": (48, cin, 1, 1),
                      f"{name}.branch5x5_2": (64, 48, 5, 5), f"{name}.branch3x3dbl_1": (64, cin, 1, 1),
                      f"{name}.branch3x3dbl_2": (96, 64, 3, 3), f"{name}.branch3x3dbl_3": (96, 96, 3, 3),
                      f"{name}.branch_pool": (pool, cin, 1, 1)})
    convs.update({"Mixed_6a.branch3x3": (384, 288, 3, 3), "Mixed_6a.branch3x3dbl_1": (64, 288, 1, 1),
                  "Mixed_6a.branch3x3dbl_2": (96, 64, 3, 3), "Mixed_6a.branch3x3dbl_3": (96, 96, 3, 3)})
    for name, c7 in (("Mixed_6b", 128), ("Mixed_6c", 160), ("Mixed_6d", 160), ("Mixed_6e", 192)):
        convs.update({f"{name}.branch1x1": (192, 768, 1, 1), f"{name}.branch7x7_1": (c7, 768, 1, 1),
                      f"{name}.branch7x7_2": (c7, c7, 1, 7), f"{name}.branch7x7_3": (192, c7, 7, 1),
                      f"{name}.branch7x7dbl_1": (c7, 768, 1, 1), f"{name}.branch7x7dbl_2": (c7, c7, 7, 1),
                      f"{name}.branch7x7dbl_3": (c7, c7, 1, 7), f"{name}.branch7x7dbl_4": (c7, c7, 7, 1),
                      f"{name}.branch7x7dbl_5": (192, c7, 1, 7), f"{name}.branch_pool": (192, 768, 1, 1)})
    convs.update({"Mixed_7a.branch3x3_1": (192, 768, 1, 1), "Mixed_7a.branch3x3_2": (320, 192, 3, 3),
                  "Mixed_7a.branch7x7x3_1": (192, 768, 1, 1), "Mixed_7a.branch7x7x3_2": (192, 192, 1, 7),
                  "Mixed_7a.branch7x7x3_3": (192, 192, 7, 1), "Mixed_7a.branch7x7x3_4": (192, 192, 3, 3)})
    for name, cin in (("Mixed_7b", 1280), ("Mixed_7c", 2048)):
        convs.update({f"{name}.branch1x1": (320, cin, 1, 1), f"{name}.branch3x3_1": (384, cin, 1, 1),
                      f"{name}.branch3x3_2a": (384, 384, 1, 3), f"{name}.branch3x3_2b": (384, 384, 3, 1),
                      f"{name}.branch3x3dbl_1": (448, cin, 1, 1), f"{name}.branch3x3dbl_2": (384, 448, 3, 3),
                      f"{name}.branch3x3dbl_3a": (384, 384, 1, 3), f"{name}.branch3x3dbl_3b": (384, 384, 3, 1),
                      f"{name}.branch_pool": (192, cin, 1, 1)})
    return convs


def _fake_state_dict(rng, with_counters=True):
    sd = {}
    for name, (o, i, kh, kw) in _torchvision_fid_inception_convs().items():
        sd[f"{name}.conv.weight"] = rng.normal(size=(o, i, kh, kw)).astype(np.float32)
        sd[f"{name}.bn.weight"] = rng.uniform(0.5, 1.5, o).astype(np.float32)
        sd[f"{name}.bn.bias"] = rng.normal(size=o).astype(np.float32)
        sd[f"{name}.bn.running_mean"] = rng.normal(size=o).astype(np.float32)
        sd[f"{name}.bn.running_var"] = rng.uniform(0.5, 2, o).astype(np.float32)
        if with_counters:
            sd[f"{name}.bn.num_batches_tracked"] = np.array(0)
    sd["fc.weight"] = np.zeros((1008, 2048), np.float32)
    sd["fc.bias"] = np.zeros(1008, np.float32)
    return sd


def test_inception_spec_is_pytorch_fids_architecture():
    convs = _torchvision_fid_inception_convs()
    assert len(convs) == 94
    spec = M.inception_state_dict_spec()
    expected = {f"{n}.conv.weight": s for n, s in convs.items()}
    for n, s in convs.items():
        expected.update({f"{n}.bn.{k}": (s[0],) for k in ("weight", "bias", "running_mean", "running_var")})
    expected.update({"fc.weight": (1008, 2048), "fc.bias": (1008,)})
    assert spec == expected
    # Keras InceptionV3(include_top=False) has 21,802,784 parameters: the same convolutions
    # with 3 BatchNorm values per channel (no scale) where torch has 4.
    conv_w = sum(np.prod(s) for n, s in spec.items() if n.endswith("conv.weight"))
    channels = sum(s[0] for n, s in spec.items() if n.endswith("conv.weight"))
    assert conv_w + 3 * channels == 21_802_784


def test_loader_maps_every_key_and_layout(tmp_path):
    from mwmjax.checkpoints import save_torch_like

    rng = np.random.default_rng(0)
    sd = _fake_state_dict(rng)
    path = tmp_path / M.FID_WEIGHTS_NAME
    save_torch_like(path, sd)  # a torch.save-format file, as pytorch-fid ships its weights
    params = M.load_inception(path)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(M.inception_params_from_state_dict(sd))
    leaves = jax.tree_util.tree_leaves_with_path(params)
    assert len(leaves) == 94 * 5
    k = "Mixed_6e.branch7x7_2"
    np.testing.assert_array_equal(np.asarray(params["Mixed_6e"]["branch7x7_2"]["conv"]["kernel"]),
                                  sd[f"{k}.conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(np.asarray(params["Conv2d_1a_3x3"]["bn"]["var"]), sd["Conv2d_1a_3x3.bn.running_var"])
    np.testing.assert_array_equal(np.asarray(params["Mixed_7c"]["branch_pool"]["bn"]["scale"]), sd["Mixed_7c.branch_pool.bn.weight"])
    # same tree as init_inception, leaf for leaf
    init = M.init_inception(jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(init) == jax.tree_util.tree_structure(params)
    assert all(a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(init), jax.tree_util.tree_leaves(params)))
    M.inception_params_from_state_dict(_fake_state_dict(rng, with_counters=False))
    bad = dict(sd)
    del bad["Mixed_5b.branch_pool.bn.running_mean"]
    with pytest.raises(MWMError, match="1 missing"):
        M.inception_params_from_state_dict(bad)
    bad = dict(sd, **{"AuxLogits.fc.weight": np.zeros((1008, 768))})
    with pytest.raises(MWMError, match="1 unexpected"):
        M.inception_params_from_state_dict(bad)
    bad = dict(sd, **{"Mixed_7b.branch1x1.conv.weight": np.zeros((320, 1280, 3, 3))})
    with pytest.raises(MWMError, match="shape"):
        M.inception_params_from_state_dict(bad)
    with pytest.raises(MWMError, match="not found"):
        M.load_inception("/nonexistent/pt_inception-2015-12-05-6726825d.pth")


def test_bilinear_resize_is_torchs_align_corners_false():
    up = np.asarray(M.resize_bilinear(jnp.asarray([0.0, 1.0]).reshape(1, 2, 1, 1), (4, 1)))[0, :, 0, 0]
    np.testing.assert_allclose(up, [0.0, 0.25, 0.75, 1.0])  # F.interpolate's documented result
    x = np.random.default_rng(0).normal(size=(1, 6, 4, 2)).astype(np.float32)
    down = np.asarray(M.resize_bilinear(jnp.asarray(x), (3, 2)))
    want = 0.25 * (x[:, 0::2, 0::2] + x[:, 1::2, 0::2] + x[:, 0::2, 1::2] + x[:, 1::2, 1::2])
    np.testing.assert_allclose(down, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(M.resize_bilinear(jnp.asarray(x), (6, 4))), x, atol=1e-7)


def test_average_pool_excludes_padding():
    x = jnp.arange(16.0).reshape(1, 4, 4, 1)
    y = np.asarray(M._avg_pool_exclude_pad(x))[0, :, :, 0]
    assert y[0, 0] == pytest.approx(np.mean([0, 1, 4, 5]))
    assert y[1, 1] == pytest.approx(np.mean([0, 1, 2, 4, 5, 6, 8, 9, 10]))


@pytest.fixture(scope="module")
def inception_params():
    return M.init_inception(jax.random.PRNGKey(0))


def test_inception_forward_shape_and_determinism(inception_params):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (2, 64, 80, 3)).astype(np.float32)
    fn = jax.jit(lambda p, im: M.inception_features(p, im))
    f1, f2 = np.asarray(fn(inception_params, x)), np.asarray(fn(inception_params, x))
    assert f1.shape == (2, 2048) and f1.dtype == np.float32
    np.testing.assert_array_equal(f1, f2)
    assert np.all(np.isfinite(f1)) and np.all(f1 >= 0)  # pool3 follows ReLUs
    assert not np.allclose(f1[0], f1[1])
    # each image's features depend on that image only
    np.testing.assert_allclose(np.asarray(fn(inception_params, x[::-1])), f1[::-1], rtol=1e-5, atol=1e-6)
    with pytest.raises(MWMError, match="RGB"):
        M.inception_features(inception_params, x[..., :1])


def test_fid_from_images(inception_params, monkeypatch):
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (5, 32, 32, 3)).astype(np.float32)
    none = M.fid_from_images(a, a)
    assert none["fid"] is None and "--inception-weights" in none["reason"]
    few = M.fid_from_images(a[:1], a, params=inception_params)
    assert few["fid"] is None and "at least 2" in few["reason"]
    with pytest.raises(MWMError, match="not found"):
        M.fid_from_images(a, a, weights="/nonexistent/inception.pth")
    # batching with a padded last chunk gives the features of one whole batch
    chunked = M._batched_features(inception_params, a, 3, "[-1,1]", 75)  # chunks (0, 1, 2), (3, 4 + pad)
    alone = M._batched_features(inception_params, a[[3, 4, 0]], 3, "[-1,1]", 75)
    assert chunked.shape == (5, 2048) and chunked.dtype == np.float64
    np.testing.assert_allclose(alone, chunked[[3, 4, 0]], rtol=1e-5, atol=1e-6)
    assert not np.allclose(chunked[0], chunked[1])
    # wiring: the Fréchet distance of the two sets' feature statistics (the 2048-d distance
    # itself is slow on a small CPU; the slow test below runs it)
    seen = {}
    monkeypatch.setattr(M, "frechet_distance", lambda *a: seen.setdefault("args", a) and 1.5)
    out = M.fid_from_images(a, a[[3, 4, 0]], params=inception_params, batch_size=3, size=75)
    assert out == {"fid": 1.5, "n_a": 5, "n_b": 3}
    for got, want in zip(seen["args"], (*M.feature_stats(chunked), *M.feature_stats(alone))):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-8)


def test_fid_from_images_real_value_fast(inception_params):
    """One real FID (no stub): 2048-d features of 5 and 4 images (Inception at 75 px) through the
    library's Fréchet distance, against the low-rank identity written out here: with centred
    features A (n1 × D) and B (n2 × D), Σ1 = AᵀA/(n1−1), Σ2 = BᵀB/(n2−1), and Tr √(Σ1Σ2) is the
    nuclear norm of A·Bᵀ/√((n1−1)(n2−1)) (the nonzero eigenvalues of Σ1Σ2 are the squared
    singular values), so the 2048² eigenproblem becomes a 5 × 4 SVD."""
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, 1, (5, 40, 40, 3)).astype(np.float32)
    b = np.clip(a[:4] * 0.5 + 0.3, -1, 1)
    got = M.fid_from_images(a, b, params=inception_params, batch_size=5, size=75)
    fa = np.asarray(jax.jit(lambda p, x: M.inception_features(p, x, size=75))(inception_params, a), np.float64)
    fb = np.asarray(jax.jit(lambda p, x: M.inception_features(p, x, size=75))(inception_params, b), np.float64)
    ca, cb = fa - fa.mean(0), fb - fb.mean(0)
    tr_a, tr_b = (ca**2).sum() / 4, (cb**2).sum() / 3
    nuclear = np.linalg.svd(ca @ cb.T / np.sqrt(4 * 3), compute_uv=False).sum()
    want = float(((fa.mean(0) - fb.mean(0)) ** 2).sum() + tr_a + tr_b - 2 * nuclear)
    assert got["n_a"] == 5 and got["n_b"] == 4 and want > 1e-2
    assert got["fid"] == pytest.approx(want, rel=1e-4, abs=1e-6)


@pytest.mark.slow
def test_fid_from_images_end_to_end(inception_params):
    a = np.random.default_rng(1).uniform(-1, 1, (6, 40, 40, 3)).astype(np.float32)
    b = np.clip(a * 0.5 + 0.3, -1, 1)
    same = M.fid_from_images(a, a[::-1], params=inception_params, batch_size=4)
    assert same["n_a"] == 6 and abs(same["fid"]) < 1e-3
    assert M.fid_from_images(a, b, params=inception_params, batch_size=4)["fid"] > 1e-2
