"""SD-VAE (diffusers AutoencoderKL) against diffusers' numbers, and its loader's checks."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from mwmjax import checkpoints, nn, vae
from mwmjax.checkpoints import diffusers
from mwmjax.errors import MWMError


def nhwc(x):
    return np.transpose(x, (0, 2, 3, 1))


@pytest.fixture(scope="module")
def tiny(fixtures):
    return diffusers.load_vae(fixtures / "vae_tiny")


@pytest.fixture(scope="module")
def io(fixtures):
    return np.load(fixtures / "vae_io.npz")


@pytest.fixture(scope="module")
def encoded(tiny, io):
    params, cfg = tiny
    return jax.jit(lambda p, x: vae.encode(p, cfg, x))(params, nhwc(io["image"]))


def test_encode_matches_diffusers(encoded, io):
    mean, logvar = encoded
    np.testing.assert_allclose(mean, nhwc(io["mean"]), atol=1e-4, rtol=0)
    np.testing.assert_allclose(logvar, nhwc(io["logvar"]), atol=1e-4, rtol=0)


def test_decode_matches_diffusers(tiny, io):
    params, cfg = tiny
    out = jax.jit(lambda p, z: vae.decode(p, cfg, z))(params, nhwc(io["mean"]))
    np.testing.assert_allclose(out, nhwc(io["decoded"]), atol=1e-4, rtol=0)


def test_config_from_diffusers_json(fixtures, tiny):
    _, cfg = tiny
    assert cfg.block_out_channels == (32, 32, 64, 64) and cfg.layers_per_block == 2
    assert cfg.scaling_factor == vae.SD_LATENT_SCALE and cfg.shift_factor is None
    assert cfg.downsample_factor == 8
    assert vae.VAEConfig.from_dict(cfg.to_dict()) == cfg
    assert vae.VAEConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    hash(cfg)  # static argument of jit


@pytest.mark.parametrize(
    "patch", [{"down_block_types": ["DownBlock2D"]}, {"act_fn": "gelu"}, {"_class_name": "AutoencoderTiny"}]
)
def test_config_rejects_other_architectures(fixtures, patch):
    d = json.loads((fixtures / "vae_tiny" / "config.json").read_text())
    d.update(patch)
    with pytest.raises(MWMError):
        vae.VAEConfig.from_dict(d)


def test_sample_latent_is_the_reparameterised_draw(encoded):
    mean, logvar = encoded
    key = jax.random.PRNGKey(3)
    z = vae.sample_latent(key, mean, logvar)
    np.testing.assert_allclose(z, mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape), rtol=1e-6)
    assert not np.allclose(z, mean)
    np.testing.assert_array_equal(z, vae.sample_latent(key, mean, logvar))


def test_init_matches_loaded_structure(fixtures, tiny):
    params, cfg = tiny
    rand = jax.eval_shape(lambda: vae.init_vae(jax.random.PRNGKey(0), cfg))
    shapes = lambda t: jax.tree_util.tree_map(lambda x: x.shape, t)  # noqa: E731
    assert shapes(rand) == shapes(params)
    sd = load_file(str(fixtures / "vae_tiny" / "diffusion_pytorch_model.safetensors"))
    assert nn.num_params(params) == sum(v.size for v in sd.values())


def _copy_tiny(fixtures, tmp_path, rename=None, drop=None):
    d = tmp_path / "vae"
    d.mkdir()
    shutil.copy(fixtures / "vae_tiny" / "config.json", d / "config.json")
    sd = load_file(str(fixtures / "vae_tiny" / "diffusion_pytorch_model.safetensors"))
    if rename:
        sd = {rename(k): v for k, v in sd.items()}
    if drop:
        sd.pop(drop)
    save_file(sd, str(d / "diffusion_pytorch_model.safetensors"))
    return d


def _old_attention_names(k):
    for new, old in (("to_q", "query"), ("to_k", "key"), ("to_v", "value"), ("to_out.0", "proj_attn")):
        k = k.replace(f"attentions.0.{new}.", f"attentions.0.{old}.")
    return k


def test_loads_deprecated_attention_names(fixtures, tmp_path, tiny):
    # Older uploads (sd-vae-ft-ema's among them) name the mid-block attention query/key/value/proj_attn.
    params, _ = tiny
    d = _copy_tiny(fixtures, tmp_path, rename=_old_attention_names)
    assert any(".query." in k for k in load_file(str(d / "diffusion_pytorch_model.safetensors")))
    old, _ = diffusers.load_vae(d)
    jax.tree_util.tree_map(np.testing.assert_array_equal, old, params)


def test_load_from_pipeline_folder_and_weights_file(fixtures, tmp_path, tiny):
    params, _ = tiny
    pipe = tmp_path / "pipe"
    shutil.copytree(fixtures / "vae_tiny", pipe / "vae")
    for p in (pipe, pipe / "vae" / "diffusion_pytorch_model.safetensors"):
        got, _ = diffusers.load_vae(p)
        jax.tree_util.tree_map(np.testing.assert_array_equal, got, params)


def test_loads_torch_bin_weights(fixtures, tmp_path, tiny):
    # diffusers folders may hold diffusion_pytorch_model.bin (a torch.save state dict) instead
    params, _ = tiny
    d = tmp_path / "vae_bin"
    d.mkdir()
    shutil.copy(fixtures / "vae_tiny" / "config.json", d / "config.json")
    sd = load_file(str(fixtures / "vae_tiny" / "diffusion_pytorch_model.safetensors"))
    checkpoints.save_torch_like(d / "diffusion_pytorch_model.bin", sd)
    got, _ = diffusers.load_vae(d)
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, params)


def test_missing_key_is_named(fixtures, tmp_path):
    d = _copy_tiny(fixtures, tmp_path, drop="decoder.conv_out.bias")
    with pytest.raises(MWMError, match="decoder.conv_out.bias"):
        diffusers.load_vae(d)


def test_unexpected_key_is_named(fixtures, tmp_path):
    d = _copy_tiny(fixtures, tmp_path, rename=lambda k: k.replace("encoder.conv_in.", "encoder.conv_first."))
    with pytest.raises(MWMError, match="conv_in|conv_first"):
        diffusers.load_vae(d)


def test_config_that_does_not_fit_the_weights(fixtures, tmp_path):
    d = _copy_tiny(fixtures, tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    cfg["block_out_channels"] = [32, 32, 64, 128]
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(MWMError, match="shape"):
        diffusers.load_vae(d)


def test_missing_files(tmp_path):
    with pytest.raises(MWMError, match="does not exist"):
        diffusers.load_vae(tmp_path / "nope")
    with pytest.raises(MWMError, match="diffusion_pytorch_model"):
        diffusers.load_vae(tmp_path)
    w = tmp_path / "w.safetensors"
    w.write_bytes(b"")
    with pytest.raises(MWMError, match="config.json"):
        diffusers.load_vae(w)


def test_bad_input_shape(tiny):
    params, cfg = tiny
    with pytest.raises(MWMError, match="divisible by 8"):
        vae.encode(params, cfg, jnp.zeros((1, 30, 32, 3)))
    with pytest.raises(MWMError, match="latents"):
        vae.decode(params, cfg, jnp.zeros((1, 4, 4, 3)))


def test_gradients_flow_through_decode(tiny, io):
    params, cfg = tiny
    z = jnp.asarray(nhwc(io["mean"]))
    g = jax.jit(jax.grad(lambda z: jnp.mean(vae.decode(params, cfg, z) ** 2)))(z)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0


def test_save_vae_writes_what_diffusers_wrote(fixtures, tiny, tmp_path):
    """Our diffusers writer reproduces the fixture folder diffusers itself wrote: every key, layout
    and value, and the config fields that define the computation; it loads back to the same model."""
    params, cfg = tiny
    out = diffusers.save_vae(tmp_path / "vae", params, cfg, sample_size=32)
    want = load_file(str(fixtures / "vae_tiny" / "diffusion_pytorch_model.safetensors"))
    got = load_file(str(out / "diffusion_pytorch_model.safetensors"))
    assert sorted(got) == sorted(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    ref_cfg = json.loads((fixtures / "vae_tiny" / "config.json").read_text())
    new_cfg = json.loads((out / "config.json").read_text())
    assert {k: v for k, v in new_cfg.items() if k != "_diffusers_version"} == \
        {k: v for k, v in ref_cfg.items() if k != "_diffusers_version"}
    p2, cfg2 = diffusers.load_vae(out)
    assert cfg2 == cfg
    x = jnp.linspace(-1, 1, 2 * 32 * 32 * 3).reshape(2, 32, 32, 3)
    np.testing.assert_array_equal(np.asarray(vae.decode(p2, cfg2, vae.encode(p2, cfg2, x)[0])),
                                  np.asarray(vae.decode(params, cfg, vae.encode(params, cfg, x)[0])))
