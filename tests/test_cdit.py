"""CDiT parity with NWM's PyTorch forward (cdit_io.npz) and the checkpoint round trip."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import cdit, nn
from mwmjax.checkpoints.nwm import from_params, load_nwm, save_nwm
from mwmjax.errors import MWMError


def nhwc(a):
    return np.moveaxis(a, -3, -1)


@pytest.fixture(scope="module")
def model(fixtures):
    return load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)


@pytest.fixture(scope="module")
def io(fixtures):
    return dict(np.load(fixtures / "cdit_io.npz"))


def test_config_inferred(model):
    _, cfg = model
    assert (cfg.input_size, cfg.patch_size, cfg.hidden_size, cfg.depth, cfg.context_size) == (8, 2, 96, 2, 4)
    assert cfg.learn_sigma and cfg.out_channels == 8


def test_forward_matches_nwm(model, io):
    params, cfg = model
    out = jax.jit(cdit.apply, static_argnums=1)(
        params, cfg, nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"]
    )
    np.testing.assert_allclose(np.asarray(out), nhwc(io["out"]), rtol=1e-4, atol=1e-5)


def test_which_model_and_which_ema_load_their_own_weights(fixtures, io):
    """The checkpoint's "model" weights are "ema" + N(0, 0.01): each must reproduce its own
    reference forward (cdit_io_model.npz / cdit_io.npz), and not the other's."""
    p_ema, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", which="ema", num_heads=4)
    p_model, cfg_m = load_nwm(fixtures / "cdit_nwm.pth.tar", which="model", num_heads=4)
    assert cfg_m == cfg and jax.tree_util.tree_structure(p_ema) == jax.tree_util.tree_structure(p_model)
    args = (nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"])
    f = jax.jit(cdit.apply, static_argnums=1)
    out_ema, out_model = np.asarray(f(p_ema, cfg, *args)), np.asarray(f(p_model, cfg, *args))
    want_model = nhwc(np.load(fixtures / "cdit_io_model.npz")["out"])
    np.testing.assert_allclose(out_model, want_model, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out_ema, nhwc(io["out"]), rtol=1e-4, atol=1e-5)
    # the two references are far apart compared with the tolerance, so a swapped `which` fails
    assert np.abs(want_model - nhwc(io["out"])).max() > 100 * 1e-4 * np.abs(want_model).max()


def test_vmap_and_bf16(model, io):
    params, cfg = model
    args = (nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"])
    ref = cdit.apply(params, cfg, *args)
    per = jax.vmap(lambda *a: cdit.apply(params, cfg, *(x[None] for x in a))[0])(*args)
    np.testing.assert_allclose(per, ref, rtol=1e-4, atol=1e-5)
    cfg16 = cdit.CDiTConfig(**{**cfg.to_dict(), "dtype": "bfloat16"})
    out16 = cdit.apply(params, cfg16, *args)
    assert out16.dtype == jnp.float32
    rel = np.linalg.norm(np.asarray(out16) - np.asarray(ref)) / np.linalg.norm(np.asarray(ref))
    assert rel < 0.05, rel


def test_init_is_identity_gated():
    cfg = cdit.CDiTConfig(input_size=8, hidden_size=48, depth=2, num_heads=4, context_size=2)
    params = cdit.init(jax.random.PRNGKey(0), cfg)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 8, 8, 4))
    xc = jax.random.normal(jax.random.PRNGKey(2), (2, 2, 8, 8, 4))
    out = cdit.apply(params, cfg, x, jnp.array([3, 500]), jnp.zeros((2, 3)), xc, jnp.zeros((2,)))
    assert out.shape == (2, 8, 8, 8) and float(jnp.abs(out).max()) == 0.0
    assert nn.num_params(params) == sum(int(np.prod(s)) for s in
                                          __import__("mwmjax.checkpoints.nwm", fromlist=["x"]).expected_keys(cfg).values())


def test_presets():
    xl = cdit.CDiTConfig.preset("CDiT-XL/2")
    assert (xl.depth, xl.hidden_size, xl.num_heads, xl.input_size, xl.context_size) == (28, 1152, 16, 28, 4)
    assert cdit.CDiTConfig.preset("CDiT-S/2", context_size=2).context_size == 2
    with pytest.raises(MWMError, match="preset"):
        cdit.CDiTConfig.preset("CDiT-H/2")


def test_save_nwm_round_trip(model, fixtures, tmp_path):
    params, cfg = model
    path = tmp_path / "cdit.safetensors"
    save_nwm(path, params, cfg)
    from safetensors.numpy import load_file

    sd = load_file(str(path))
    keys = json.loads((fixtures / "cdit_keys.json").read_text())
    assert [k for k, _ in keys] == list(from_params(params, cfg))
    assert {k: list(v.shape) for k, v in sd.items()} == {k: s for k, s in keys}
    back, cfg2 = load_nwm(path, num_heads=4)
    assert cfg2 == cfg
    jax.tree_util.tree_map(np.testing.assert_array_equal, back, params)


def test_load_nwm_errors(fixtures, tmp_path):
    from safetensors.numpy import save_file

    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)
    sd = from_params(params, cfg)
    del sd["blocks.1.mlp.fc2.bias"]
    save_file(sd, str(tmp_path / "bad.safetensors"))
    with pytest.raises(MWMError, match="blocks.1.mlp.fc2.bias"):
        load_nwm(tmp_path / "bad.safetensors", num_heads=4)
    with pytest.raises(MWMError, match="num_heads"):
        load_nwm(fixtures / "cdit_nwm.pth.tar")
    with pytest.raises(MWMError, match="which"):
        load_nwm(fixtures / "cdit_nwm.pth.tar", which="nope", num_heads=4)


def test_loading_does_not_import_torch(fixtures):
    code = (
        "import sys\nfrom mwmjax.checkpoints.nwm import load_nwm\n"
        f"load_nwm({str(fixtures / 'cdit_nwm.pth.tar')!r}, num_heads=4)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_context_noise_conditioning_adds_one_embedding_and_nothing_else(model, io):
    """A context-noise model is the NWM model plus one scalar embedding added to the conditioning:
    with that embedding's output zeroed it reproduces the NWM forward exactly, whatever the level;
    with it live, the level changes the output and an omitted level means 0."""
    import dataclasses

    params, cfg = model
    ncfg = dataclasses.replace(cfg, context_noise=True)
    extra = cdit.init(jax.random.PRNGKey(3), ncfg)["ctx_noise_embedder"]
    args = (nhwc(io["x"]), io["t"], io["y"], nhwc(io["x_cond"]), io["rel_t"])
    b = args[0].shape[0]
    f = jax.jit(cdit.apply, static_argnums=1)
    dead = {**params, "ctx_noise_embedder": {"fc1": extra["fc1"],
                                             "fc2": {k: jnp.zeros_like(v) for k, v in extra["fc2"].items()}}}
    for level in (0.0, 0.5):
        np.testing.assert_allclose(np.asarray(f(dead, ncfg, *args, jnp.full((b,), level))), nhwc(io["out"]),
                                   rtol=1e-4, atol=1e-5)
    live = {**params, "ctx_noise_embedder": extra}
    none, zero, half = (np.asarray(f(live, ncfg, *args, lv)) for lv in (None, jnp.zeros((b,)), jnp.full((b,), 0.5)))
    np.testing.assert_array_equal(none, zero)
    assert np.abs(half - zero).max() > 1e-3
    with pytest.raises(MWMError, match="context_noise"):
        cdit.apply(params, cfg, *args, jnp.zeros((b,)))
    with pytest.raises(MWMError, match="context_noise_infer"):
        dataclasses.replace(cfg, context_noise_infer=0.1)
    assert "ctx_noise_embedder" not in cdit.init(jax.random.PRNGKey(0), cfg)
