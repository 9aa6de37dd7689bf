"""One encode/decode interface over the SD-VAE and raw pixels, so the world model does not care
which one it runs in.

Latents are what the diffusion model sees: for the VAE, (z − shift_factor) · scaling_factor with z
the posterior mean or a draw (diffusers' convention; SD 1.x: shift none, scale 0.18215); for the
pixel tokenizer, optionally average-pooled, space-to-depth'd images times a fixed scale. The
`TokenizerConfig` is saved inside a model's checkpoint metadata, so it round-trips through a dict.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp

from mwmjax import config, nn, vae
from mwmjax.checkpoints.diffusers import load_vae
from mwmjax.errors import MWMError

KINDS = ("vae", "pixel")


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
    """kind "vae": `vae` is the VAE's architecture and latent scale; `vae_path` the diffusers
    folder its weights were loaded from (the default of `load_tokenizer`). A run config may give
    `vae_path` alone: `resolve_tokenizer` reads the architecture from the folder.
    kind "pixel": images are average-pooled by `pool`, rearranged by `space_to_depth` s
    ((H, W, 3) -> (H/s, W/s, 3s²)) and multiplied by `scale`.
    `dtype` is the dtype of the VAE's convolution and projection operands ("bfloat16": bf16
    products accumulated in float32; weights, activations, latents and images stay float32); the
    pixel tokenizer ignores it."""

    kind: str = "pixel"
    space_to_depth: int = 1
    pool: int = 1
    scale: float = 1.0
    vae: vae.VAEConfig | None = None
    vae_path: str | None = None
    dtype: str = "float32"

    def __post_init__(self):
        if self.kind not in KINDS:
            raise MWMError(f"tokenizer kind must be one of {KINDS}, got {self.kind!r}")
        if self.dtype not in nn.COMPUTE_DTYPES:
            raise MWMError(f"tokenizer dtype must be one of {sorted(nn.COMPUTE_DTYPES)}, got {self.dtype!r}")
        if self.kind == "vae" and self.vae is None and not self.vae_path:
            raise MWMError("a 'vae' tokenizer needs its VAE config or vae_path, a diffusers AutoencoderKL folder "
                           "(e.g. sd-vae-ft-ema); build it with vae_tokenizer(path)")
        if self.space_to_depth < 1 or self.pool < 1:
            raise MWMError(f"tokenizer space_to_depth and pool must be >= 1, got {self.space_to_depth}, {self.pool}")
        if self.scale == 0:
            raise MWMError("tokenizer scale must be non-zero")

    def to_dict(self) -> dict:
        return config.to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TokenizerConfig:
        return config.from_dict(cls, d, "tokenizer")


def pixel_tokenizer(space_to_depth: int = 1, pool: int = 1, scale: float = 1.0) -> TokenizerConfig:
    return TokenizerConfig(kind="pixel", space_to_depth=space_to_depth, pool=pool, scale=scale)


def vae_tokenizer(path: str | Path) -> tuple[dict, TokenizerConfig]:
    """Load a diffusers VAE folder -> (tok_params, tok_cfg)."""
    params, cfg = load_vae(path)
    return params, TokenizerConfig(kind="vae", vae=cfg, vae_path=str(Path(path).expanduser().resolve()))


def resolve_tokenizer(tok_cfg: TokenizerConfig) -> tuple[dict | None, TokenizerConfig]:
    """(params, complete config) of a tokenizer as a run config names it: the pixel tokenizer
    has no parameters (None); a VAE given only by `vae_path` is read from that folder."""
    if tok_cfg.kind == "pixel":
        return None, tok_cfg
    if tok_cfg.vae is None:
        params, cfg = vae_tokenizer(tok_cfg.vae_path)
        return params, dataclasses.replace(cfg, dtype=tok_cfg.dtype)
    return load_tokenizer(tok_cfg), tok_cfg


def _vae(tok_cfg: TokenizerConfig) -> vae.VAEConfig:
    if tok_cfg.vae is None:
        raise MWMError(f"the VAE tokenizer at {tok_cfg.vae_path} is not loaded yet: use resolve_tokenizer(cfg)")
    return tok_cfg.vae


def load_tokenizer(tok_cfg: TokenizerConfig, vae_path: str | Path | None = None) -> dict:
    """The parameters `tok_cfg` needs: {} for pixels; the VAE's weights from `vae_path` (default
    `tok_cfg.vae_path`), checked to be the architecture the config records."""
    if tok_cfg.kind == "pixel":
        return {}
    path = vae_path or tok_cfg.vae_path
    if not path:
        raise MWMError("this model uses the VAE tokenizer but records no VAE path: pass the diffusers VAE folder")
    params, cfg = load_vae(path)
    if cfg != _vae(tok_cfg):
        raise MWMError(f"the VAE at {path} is not the one this model was trained with ({cfg} != {tok_cfg.vae})")
    return params


def latent_scale(tok_cfg: TokenizerConfig) -> float:
    return _vae(tok_cfg).scaling_factor if tok_cfg.kind == "vae" else tok_cfg.scale


def _pixel_factor(tok_cfg: TokenizerConfig) -> int:
    return tok_cfg.pool * tok_cfg.space_to_depth


def latent_shape(tok_cfg: TokenizerConfig, image_hw: tuple[int, int]) -> tuple[int, int, int]:
    """(h, w, c) of the latents of (H, W) images."""
    h, w = image_hw
    if tok_cfg.kind == "vae":
        f, c = _vae(tok_cfg).downsample_factor, _vae(tok_cfg).latent_channels
    else:
        f, c = _pixel_factor(tok_cfg), 3 * tok_cfg.space_to_depth**2
    if h % f or w % f:
        raise MWMError(f"image size {h}x{w} must be divisible by the tokenizer's downsampling factor {f}")
    return h // f, w // f, c


def space_to_depth(x: jax.Array, s: int) -> jax.Array:
    """(B, H, W, C) -> (B, H/s, W/s, s·s·C), channels ordered (dy, dx, c)."""
    if s == 1:
        return x
    b, h, w, c = x.shape
    x = x.reshape(b, h // s, s, w // s, s, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // s, w // s, s * s * c)


def depth_to_space(x: jax.Array, s: int) -> jax.Array:
    """Inverse of `space_to_depth`: (B, h, w, s·s·C) -> (B, h·s, w·s, C)."""
    if s == 1:
        return x
    b, h, w, cs = x.shape
    c = cs // (s * s)
    x = x.reshape(b, h, w, s, s, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h * s, w * s, c)


def tokenizer_encode(tok_params: dict, tok_cfg: TokenizerConfig, images: jax.Array, key=None) -> jax.Array:
    """images: (B, H, W, 3) in [-1, 1] -> latents (B, h, w, c), already scaled.

    key None: the VAE posterior mean; a key: a posterior draw. The pixel tokenizer ignores key.
    """
    latent_shape(tok_cfg, images.shape[1:3])
    if tok_cfg.kind == "vae":
        v = _vae(tok_cfg)
        mean, logvar = vae.encode(tok_params, v, images, nn.COMPUTE_DTYPES[tok_cfg.dtype])
        z = mean if key is None else vae.sample_latent(key, mean, logvar)
        if v.shift_factor is not None:
            z = z - v.shift_factor
        return z * v.scaling_factor
    x = nn.avg_pool(images, tok_cfg.pool) if tok_cfg.pool > 1 else images
    return space_to_depth(x, tok_cfg.space_to_depth) * tok_cfg.scale


def tokenizer_decode(tok_params: dict, tok_cfg: TokenizerConfig, latents: jax.Array) -> jax.Array:
    """latents: (B, h, w, c), scaled -> images (B, H, W, 3) in [-1, 1], not clipped."""
    if tok_cfg.kind == "vae":
        v = _vae(tok_cfg)
        z = latents / v.scaling_factor
        if v.shift_factor is not None:
            z = z + v.shift_factor
        return vae.decode(tok_params, v, z, nn.COMPUTE_DTYPES[tok_cfg.dtype])
    x = depth_to_space(latents / tok_cfg.scale, tok_cfg.space_to_depth)
    if tok_cfg.pool > 1:
        x = jnp.repeat(jnp.repeat(x, tok_cfg.pool, axis=1), tok_cfg.pool, axis=2)
    return x
