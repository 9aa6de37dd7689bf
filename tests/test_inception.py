"""pytorch-fid's FID Inception of mwmjax.inception: its architecture and state_dict layout, the
loader, its resize and pooling, the forward pass, and FID from images."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import inception as I
from mwmjax import metrics as M
from mwmjax.errors import MWMError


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
    spec = I.inception_state_dict_spec()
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
    path = tmp_path / I.FID_WEIGHTS_NAME
    save_torch_like(path, sd)  # a torch.save-format file, as pytorch-fid ships its weights
    params = I.load_inception(path)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(I.inception_params_from_state_dict(sd))
    leaves = jax.tree_util.tree_leaves_with_path(params)
    assert len(leaves) == 94 * 5
    k = "Mixed_6e.branch7x7_2"
    np.testing.assert_array_equal(np.asarray(params["Mixed_6e"]["branch7x7_2"]["conv"]["kernel"]),
                                  sd[f"{k}.conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(np.asarray(params["Conv2d_1a_3x3"]["bn"]["var"]), sd["Conv2d_1a_3x3.bn.running_var"])
    np.testing.assert_array_equal(np.asarray(params["Mixed_7c"]["branch_pool"]["bn"]["scale"]), sd["Mixed_7c.branch_pool.bn.weight"])
    # same tree as init_inception, leaf for leaf
    init = I.init_inception(jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(init) == jax.tree_util.tree_structure(params)
    assert all(a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(init), jax.tree_util.tree_leaves(params)))
    I.inception_params_from_state_dict(_fake_state_dict(rng, with_counters=False))
    bad = dict(sd)
    del bad["Mixed_5b.branch_pool.bn.running_mean"]
    with pytest.raises(MWMError, match="1 missing"):
        I.inception_params_from_state_dict(bad)
    bad = dict(sd, **{"AuxLogits.fc.weight": np.zeros((1008, 768))})
    with pytest.raises(MWMError, match="1 unexpected"):
        I.inception_params_from_state_dict(bad)
    bad = dict(sd, **{"Mixed_7b.branch1x1.conv.weight": np.zeros((320, 1280, 3, 3))})
    with pytest.raises(MWMError, match="shape"):
        I.inception_params_from_state_dict(bad)
    with pytest.raises(MWMError, match="not found"):
        I.load_inception("/nonexistent/pt_inception-2015-12-05-6726825d.pth")


def test_bilinear_resize_is_torchs_align_corners_false():
    up = np.asarray(I.resize_bilinear(jnp.asarray([0.0, 1.0]).reshape(1, 2, 1, 1), (4, 1)))[0, :, 0, 0]
    np.testing.assert_allclose(up, [0.0, 0.25, 0.75, 1.0])  # F.interpolate's documented result
    x = np.random.default_rng(0).normal(size=(1, 6, 4, 2)).astype(np.float32)
    down = np.asarray(I.resize_bilinear(jnp.asarray(x), (3, 2)))
    want = 0.25 * (x[:, 0::2, 0::2] + x[:, 1::2, 0::2] + x[:, 0::2, 1::2] + x[:, 1::2, 1::2])
    np.testing.assert_allclose(down, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(I.resize_bilinear(jnp.asarray(x), (6, 4))), x, atol=1e-7)


def test_average_pool_excludes_padding():
    x = jnp.arange(16.0).reshape(1, 4, 4, 1)
    y = np.asarray(I._avg_pool_exclude_pad(x))[0, :, :, 0]
    assert y[0, 0] == pytest.approx(np.mean([0, 1, 4, 5]))
    assert y[1, 1] == pytest.approx(np.mean([0, 1, 2, 4, 5, 6, 8, 9, 10]))


@pytest.fixture(scope="module")
def inception_params():
    return I.init_inception(jax.random.PRNGKey(0))


def test_inception_forward_shape_and_determinism(inception_params):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (2, 64, 80, 3)).astype(np.float32)
    fn = jax.jit(lambda p, im: I.inception_features(p, im))
    f1, f2 = np.asarray(fn(inception_params, x)), np.asarray(fn(inception_params, x))
    assert f1.shape == (2, 2048) and f1.dtype == np.float32
    np.testing.assert_array_equal(f1, f2)
    assert np.all(np.isfinite(f1)) and np.all(f1 >= 0)  # pool3 follows ReLUs
    assert not np.allclose(f1[0], f1[1])
    # each image's features depend on that image only
    np.testing.assert_allclose(np.asarray(fn(inception_params, x[::-1])), f1[::-1], rtol=1e-5, atol=1e-6)
    with pytest.raises(MWMError, match="RGB"):
        I.inception_features(inception_params, x[..., :1])


def test_fid_from_images(inception_params, monkeypatch):
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (5, 32, 32, 3)).astype(np.float32)
    none = I.fid_from_images(a, a)
    assert none["fid"] is None and "--inception-weights" in none["reason"]
    few = I.fid_from_images(a[:1], a, params=inception_params)
    assert few["fid"] is None and "at least 2" in few["reason"]
    with pytest.raises(MWMError, match="not found"):
        I.fid_from_images(a, a, weights="/nonexistent/inception.pth")
    # batching with a padded last chunk gives the features of one whole batch
    chunked = I._batched_features(inception_params, a, 3, "[-1,1]", 75)  # chunks (0, 1, 2), (3, 4 + pad)
    alone = I._batched_features(inception_params, a[[3, 4, 0]], 3, "[-1,1]", 75)
    assert chunked.shape == (5, 2048) and chunked.dtype == np.float64
    np.testing.assert_allclose(alone, chunked[[3, 4, 0]], rtol=1e-5, atol=1e-6)
    assert not np.allclose(chunked[0], chunked[1])
    # wiring: the Fréchet distance of the two sets' feature statistics (the 2048-d distance
    # itself is slow on a small CPU; the slow test below runs it)
    seen = {}
    monkeypatch.setattr(M, "frechet_distance", lambda *a: seen.setdefault("args", a) and 1.5)
    out = I.fid_from_images(a, a[[3, 4, 0]], params=inception_params, batch_size=3, size=75)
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
    got = I.fid_from_images(a, b, params=inception_params, batch_size=5, size=75)
    fa = np.asarray(jax.jit(lambda p, x: I.inception_features(p, x, size=75))(inception_params, a), np.float64)
    fb = np.asarray(jax.jit(lambda p, x: I.inception_features(p, x, size=75))(inception_params, b), np.float64)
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
    same = I.fid_from_images(a, a[::-1], params=inception_params, batch_size=4)
    assert same["n_a"] == 6 and abs(same["fid"]) < 1e-3
    assert I.fid_from_images(a, b, params=inception_params, batch_size=4)["fid"] > 1e-2
