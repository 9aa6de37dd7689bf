"""The tokenizer interface: pixel space-to-depth round trips, VAE scaling in one place, config I/O."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwmjax import tokenizer as tk
from mwmjax import vae
from mwmjax.errors import MWMError


@pytest.fixture(scope="module")
def vae_tok(fixtures):
    return tk.vae_tokenizer(fixtures / "vae_tiny")


@pytest.fixture(scope="module")
def images(fixtures):
    return jnp.asarray(np.transpose(np.load(fixtures / "vae_io.npz")["image"], (0, 2, 3, 1)))


@settings(max_examples=30, deadline=None)
@given(
    s=st.sampled_from([1, 2, 4]),
    pool=st.sampled_from([1, 2]),
    scale=st.floats(0.1, 4.0),
    hw=st.sampled_from([(8, 8), (8, 16), (16, 8)]),
    seed=st.integers(0, 2**31 - 1),
)
def test_pixel_round_trip_is_exact(s, pool, scale, hw, seed):
    cfg = tk.pixel_tokenizer(space_to_depth=s, pool=pool, scale=scale)
    small = np.random.default_rng(seed).uniform(-1, 1, (2, hw[0] // pool, hw[1] // pool, 3)).astype(np.float32)
    x = np.repeat(np.repeat(small, pool, 1), pool, 2)  # constant on pool blocks: what pooling keeps
    z = tk.tokenizer_encode({}, cfg, x)
    assert z.shape == (2, *tk.latent_shape(cfg, hw))
    np.testing.assert_allclose(tk.tokenizer_decode({}, cfg, z), x, rtol=1e-6, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(s=st.sampled_from([1, 2, 3]), seed=st.integers(0, 2**31 - 1))
def test_space_to_depth_inverse_both_ways(s, seed):
    x = np.random.default_rng(seed).normal(size=(2, 3 * s, 2 * s, 5)).astype(np.float32)
    y = tk.space_to_depth(x, s)
    assert y.shape == (2, 3, 2, 5 * s * s)
    np.testing.assert_array_equal(tk.depth_to_space(y, s), x)
    np.testing.assert_array_equal(tk.space_to_depth(tk.depth_to_space(y, s), s), y)


def test_space_to_depth_channel_order():
    x = np.arange(1 * 4 * 4 * 3, dtype=np.float32).reshape(1, 4, 4, 3)
    y = np.asarray(tk.space_to_depth(x, 2))
    for i in range(2):
        for j in range(2):
            for dy in range(2):
                for dx in range(2):
                    np.testing.assert_array_equal(y[0, i, j, (dy * 2 + dx) * 3 : (dy * 2 + dx + 1) * 3], x[0, 2 * i + dy, 2 * j + dx])


def test_pixel_pool_averages_and_scales():
    cfg = tk.pixel_tokenizer(pool=2, scale=0.5)
    x = np.random.default_rng(0).uniform(-1, 1, (1, 4, 4, 3)).astype(np.float32)
    z = tk.tokenizer_encode({}, cfg, x)
    np.testing.assert_allclose(z, 0.5 * x.reshape(1, 2, 2, 2, 2, 3).mean(axis=(2, 4)), rtol=1e-6)


def test_pixel_rejects_indivisible_size():
    with pytest.raises(MWMError, match="divisible"):
        tk.tokenizer_encode({}, tk.pixel_tokenizer(space_to_depth=4), jnp.zeros((1, 6, 8, 3)))


def test_vae_latents_are_scaled_posterior_means(vae_tok, images):
    params, cfg = vae_tok
    mean, logvar = vae.encode(params, cfg.vae, images)
    z = tk.tokenizer_encode(params, cfg, images)
    assert z.shape == (2, *tk.latent_shape(cfg, (32, 32))) == (2, 4, 4, 4)
    np.testing.assert_allclose(z, mean * vae.SD_LATENT_SCALE, rtol=1e-6)
    key = jax.random.PRNGKey(1)
    np.testing.assert_allclose(
        tk.tokenizer_encode(params, cfg, images, key), vae.sample_latent(key, mean, logvar) * 0.18215, rtol=1e-6
    )
    # decode takes the scaled latents and undoes the scale before the VAE decoder
    np.testing.assert_allclose(tk.tokenizer_decode(params, cfg, z), vae.decode(params, cfg.vae, mean), atol=1e-5)


def test_vae_shift_factor_is_inverted(vae_tok, images):
    params, cfg = vae_tok
    shifted = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, shift_factor=0.25, scaling_factor=1.5))
    mean, _ = vae.encode(params, cfg.vae, images)
    z = tk.tokenizer_encode(params, shifted, images)
    np.testing.assert_allclose(z, (mean - 0.25) * 1.5, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(tk.tokenizer_decode(params, shifted, z), vae.decode(params, cfg.vae, mean), atol=1e-5)


def test_vae_in_bfloat16_is_float32_within_bf16_rounding(vae_tok, images):
    """dtype "bfloat16" runs the VAE in bf16 (float32 accumulation): float32 latents and images,
    close to the float32 VAE's, and not the same numbers (the setting takes effect). This tiny
    untrained VAE amplifies rounding (4 % of the largest pixel; the SD-VAE at 224, under 1 %)."""
    params, cfg = vae_tok
    low = dataclasses.replace(cfg, dtype="bfloat16")
    z, z16 = (jax.jit(tk.tokenizer_encode, static_argnums=1)(params, c, images) for c in (cfg, low))
    x, x16 = (jax.jit(tk.tokenizer_decode, static_argnums=1)(params, c, z) for c in (cfg, low))
    assert z16.dtype == x16.dtype == jnp.float32
    for a, b in ((z16, z), (x16, x)):
        rel = float(jnp.abs(a - b).max() / jnp.abs(b).max())
        assert 0 < rel < 0.06, rel


@pytest.mark.parametrize("which", ["pixel", "vae", "vae-bf16"])
def test_config_round_trips_through_json(which, vae_tok):
    cfg = tk.pixel_tokenizer(space_to_depth=2, pool=2, scale=0.7) if which == "pixel" else vae_tok[1]
    if which == "vae-bf16":
        cfg = dataclasses.replace(cfg, dtype="bfloat16")
    back = tk.TokenizerConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    hash(back)


def test_config_errors():
    with pytest.raises(MWMError, match="kind"):
        tk.TokenizerConfig(kind="vqgan")
    with pytest.raises(MWMError, match="VAE config"):
        tk.TokenizerConfig(kind="vae")
    with pytest.raises(MWMError, match="unknown fields"):
        tk.TokenizerConfig.from_dict({"kind": "pixel", "patch": 2})
    with pytest.raises(MWMError, match="tokenizer dtype must be one of"):
        tk.TokenizerConfig(kind="pixel", dtype="bf16")


def test_load_tokenizer(vae_tok, fixtures, tmp_path):
    assert tk.load_tokenizer(tk.pixel_tokenizer()) == {}
    params, cfg = vae_tok
    again = tk.load_tokenizer(cfg)
    jax.tree_util.tree_map(np.testing.assert_array_equal, again, params)
    other = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, scaling_factor=0.13025))
    with pytest.raises(MWMError, match="not the one"):
        tk.load_tokenizer(other)
    with pytest.raises(MWMError, match="no VAE path"):
        tk.load_tokenizer(dataclasses.replace(cfg, vae_path=None))
    # a run config naming the folder alone keeps its other settings
    _, resolved = tk.resolve_tokenizer(tk.TokenizerConfig(kind="vae", vae_path=str(fixtures / "vae_tiny"), dtype="bfloat16"))
    assert resolved == dataclasses.replace(cfg, dtype="bfloat16")


def test_jit_with_static_config(vae_tok, images):
    params, cfg = vae_tok
    enc = jax.jit(tk.tokenizer_encode, static_argnums=1)
    dec = jax.jit(tk.tokenizer_decode, static_argnums=1)
    z = enc(params, cfg, images)
    np.testing.assert_allclose(z, tk.tokenizer_encode(params, cfg, images), atol=1e-6)
    assert dec(params, cfg, z).shape == images.shape
    pcfg = tk.pixel_tokenizer(space_to_depth=2)
    np.testing.assert_allclose(dec({}, pcfg, enc({}, pcfg, images)), images, atol=1e-6)
