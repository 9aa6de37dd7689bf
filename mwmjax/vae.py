"""Stable Diffusion's VAE (diffusers `AutoencoderKL`) as pure functions over NHWC arrays.

Architecture, from the diffusers `config.json`: an encoder of down blocks (ResNet blocks, GroupNorm
eps 1e-6 + SiLU, a stride-2 3×3 conv after (0, 1, 0, 1) padding at the end of every block but the
last), a mid block (ResNet, single-head self-attention, ResNet), GroupNorm + SiLU + conv to
2·latent channels, and a 1×1 `quant_conv`; the decoder mirrors it with nearest ×2 upsampling and
one more ResNet per block, after a 1×1 `post_quant_conv`.

`encode`/`decode` work on *unscaled* latents (what diffusers' `latent_dist` and `decode` use); the
latent scale (0.18215 for SD 1.x, `VAEConfig.scaling_factor`) is applied only by
`mwmjax.tokenizer`, so there is exactly one place that multiplies by it.

Parameters are nested dicts mirroring the diffusers names: convs are {"kernel": HWIO, "bias"},
norms {"scale", "bias"}, the attention projections Linear {"kernel": (in, out), "bias"}.
`init_vae` is the one description of that tree; `mwmjax.checkpoints.diffusers` reads and writes
diffusers' folders through it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mwmjax import config, nn
from mwmjax.errors import MWMError

# Stable Diffusion 1.x's latent scale (sd-vae-ft-ema / sd-vae-ft-mse); the default of
# VAEConfig.scaling_factor and the only literal of it in the package.
SD_LATENT_SCALE = 0.18215

GN_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """The fields of a diffusers AutoencoderKL `config.json` that define the computation.

    The defaults are Stable Diffusion 1.x's VAE (sd-vae-ft-ema, sd-vae-ft-mse).
    """

    in_channels: int = 3
    out_channels: int = 3
    latent_channels: int = 4
    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    layers_per_block: int = 2
    norm_num_groups: int = 32
    mid_block_add_attention: bool = True
    use_quant_conv: bool = True
    use_post_quant_conv: bool = True
    scaling_factor: float = SD_LATENT_SCALE
    shift_factor: float | None = None

    def __post_init__(self):
        sizes = (self.in_channels, self.out_channels, self.latent_channels, self.layers_per_block, self.norm_num_groups)
        if not self.block_out_channels or min(sizes + self.block_out_channels) < 1:
            raise ValueError(f"channel counts, layers_per_block and norm_num_groups must be >= 1 in {self}")
        if any(c % self.norm_num_groups for c in self.block_out_channels):
            raise ValueError(f"norm_num_groups {self.norm_num_groups} must divide every block_out_channels "
                             f"{self.block_out_channels}")

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    def to_dict(self) -> dict:
        return config.to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> VAEConfig:
        """From this class's `to_dict` or a diffusers AutoencoderKL `config.json` (extra keys ignored,
        architecture variants this module does not implement rejected)."""
        cls_name = d.get("_class_name", "AutoencoderKL")
        if cls_name != "AutoencoderKL":
            raise MWMError(f"VAE config is a {cls_name!r}; only diffusers AutoencoderKL is supported")
        for key, want in (("down_block_types", "DownEncoderBlock2D"), ("up_block_types", "UpDecoderBlock2D")):
            bad = [t for t in d.get(key, []) if t != want]
            if bad:
                raise MWMError(f"VAE config {key} has {bad[0]!r}; only {want} blocks are supported")
        if d.get("act_fn", "silu") != "silu":
            raise MWMError(f"VAE config act_fn is {d['act_fn']!r}; only 'silu' is supported")
        if d.get("norm_type", "group") != "group":
            raise MWMError(f"VAE config norm_type is {d['norm_type']!r}; only 'group' is supported")
        names = {f.name for f in dataclasses.fields(cls)}
        # A null in config.json means "the default" except for shift_factor, whose default is null.
        kw = {k: d[k] for k in names if k in d and (d[k] is not None or k == "shift_factor")}
        return config.from_dict(cls, kw, "VAE config")  # checks each value's type


# ---------------------------------------------------------------------------- init
def _norm_init(c: int) -> dict:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


def _resnet_init(key, cin: int, cout: int) -> dict:
    k1, k2, k3 = jax.random.split(key, 3)
    p = {
        "norm1": _norm_init(cin),
        "conv1": nn.conv_init(k1, 3, 3, cin, cout),
        "norm2": _norm_init(cout),
        "conv2": nn.conv_init(k2, 3, 3, cout, cout),
    }
    if cin != cout:
        p["conv_shortcut"] = nn.conv_init(k3, 1, 1, cin, cout)
    return p


def _attn_init(key, c: int) -> dict:
    ks = jax.random.split(key, 4)
    p = {"group_norm": _norm_init(c)}
    for k, name in zip(ks, ("to_q", "to_k", "to_v", "to_out")):
        p[name] = nn.linear_init(k, c, c, init="torch")
    return p


def _mid_init(key, c: int, cfg: VAEConfig) -> dict:
    k1, k2, k3 = jax.random.split(key, 3)
    p = {"resnets": [_resnet_init(k1, c, c), _resnet_init(k3, c, c)]}
    if cfg.mid_block_add_attention:
        p["attention"] = _attn_init(k2, c)
    return p


def init_vae(key, cfg: VAEConfig) -> dict:
    """Random parameters in torch's default initialisation (for tests and small CPU runs)."""
    boc = cfg.block_out_channels
    keys = iter(jax.random.split(key, 64 + 8 * len(boc) * (cfg.layers_per_block + 2)))
    enc = {"conv_in": nn.conv_init(next(keys), 3, 3, cfg.in_channels, boc[0]), "down_blocks": []}
    cin = boc[0]
    for i, cout in enumerate(boc):
        blk = {"resnets": []}
        for j in range(cfg.layers_per_block):
            blk["resnets"].append(_resnet_init(next(keys), cin if j == 0 else cout, cout))
        if i < len(boc) - 1:
            blk["downsample"] = nn.conv_init(next(keys), 3, 3, cout, cout)
        enc["down_blocks"].append(blk)
        cin = cout
    enc["mid"] = _mid_init(next(keys), boc[-1], cfg)
    enc["norm_out"] = _norm_init(boc[-1])
    enc["conv_out"] = nn.conv_init(next(keys), 3, 3, boc[-1], 2 * cfg.latent_channels)

    rev = list(reversed(boc))
    dec = {"conv_in": nn.conv_init(next(keys), 3, 3, cfg.latent_channels, rev[0]), "up_blocks": []}
    dec["mid"] = _mid_init(next(keys), rev[0], cfg)
    cin = rev[0]
    for i, cout in enumerate(rev):
        blk = {"resnets": []}
        for j in range(cfg.layers_per_block + 1):
            blk["resnets"].append(_resnet_init(next(keys), cin if j == 0 else cout, cout))
        if i < len(rev) - 1:
            blk["upsample"] = nn.conv_init(next(keys), 3, 3, cout, cout)
        dec["up_blocks"].append(blk)
        cin = cout
    dec["norm_out"] = _norm_init(boc[0])
    dec["conv_out"] = nn.conv_init(next(keys), 3, 3, boc[0], cfg.out_channels)

    params = {"encoder": enc, "decoder": dec}
    lc = cfg.latent_channels
    if cfg.use_quant_conv:
        params["quant_conv"] = nn.conv_init(next(keys), 1, 1, 2 * lc, 2 * lc)
    if cfg.use_post_quant_conv:
        params["post_quant_conv"] = nn.conv_init(next(keys), 1, 1, lc, lc)
    return params


# ---------------------------------------------------------------------------- forward
# `dt` is the dtype of the convolutions' and projections' operands: the products are where bf16
# matrix units pay. Activations, norms and residual sums stay float32 and each product accumulates
# in float32, so rounding does not compound through the residual stream (speed and error against
# float32: docs/benchmarks.md, "Tokenizers and LPIPS").
def _conv(p, x, dt, **kw):
    return nn.conv2d(p, x.astype(dt), **kw).astype(jnp.float32)


def _gn_silu(p, x, groups):
    return nn.silu(nn.group_norm(p, x, groups, GN_EPS))


def _resnet(p: dict, x: jax.Array, groups: int, dt) -> jax.Array:
    h = _conv(p["conv1"], _gn_silu(p["norm1"], x, groups), dt, padding=1)
    h = _conv(p["conv2"], _gn_silu(p["norm2"], h, groups), dt, padding=1)
    if "conv_shortcut" in p:
        x = _conv(p["conv_shortcut"], x, dt, padding=0)
    return x + h


def _attention(p: dict, x: jax.Array, groups: int, dt) -> jax.Array:
    """diffusers' VAE mid-block Attention: one head of width C over the H·W tokens, residual."""
    b, h, w, c = x.shape
    t = nn.group_norm(p["group_norm"], x, groups, GN_EPS).reshape(b, h * w, 1, c).astype(dt)
    q, k, v = (nn.linear(p[n], t) for n in ("to_q", "to_k", "to_v"))
    o = nn.dot_product_attention(q, k, v)[:, :, 0]
    return x + nn.linear(p["to_out"], o).reshape(b, h, w, c).astype(jnp.float32)


def _mid(p: dict, x: jax.Array, groups: int, dt) -> jax.Array:
    x = _resnet(p["resnets"][0], x, groups, dt)
    if "attention" in p:
        x = _attention(p["attention"], x, groups, dt)
    return _resnet(p["resnets"][1], x, groups, dt)


def _check_image(cfg: VAEConfig, images: jax.Array) -> None:
    f = cfg.downsample_factor
    if images.ndim != 4 or images.shape[-1] != cfg.in_channels or images.shape[1] % f or images.shape[2] % f:
        raise MWMError(
            f"VAE input must be (B, H, W, {cfg.in_channels}) with H and W divisible by {f}; got {images.shape}"
        )


def encode(params: dict, cfg: VAEConfig, images: jax.Array, dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
    """images: (B, H, W, 3) in [-1, 1] -> posterior (mean, logvar), each (B, H/f, W/f, latent_channels),
    unscaled, float32; logvar clipped to [-30, 20] as diffusers' DiagonalGaussianDistribution does.
    `dtype`: the operand dtype of the convolutions and projections (float32 accumulation)."""
    _check_image(cfg, images)
    p, g, dt = params["encoder"], cfg.norm_num_groups, dtype
    x = _conv(p["conv_in"], images.astype(jnp.float32), dt, padding=1)
    for blk in p["down_blocks"]:
        for r in blk["resnets"]:
            x = _resnet(r, x, g, dt)
        if "downsample" in blk:
            x = _conv(blk["downsample"], x, dt, stride=2, padding=((0, 1), (0, 1)))
    x = _mid(p["mid"], x, g, dt)
    x = _conv(p["conv_out"], _gn_silu(p["norm_out"], x, g), dt, padding=1)
    if "quant_conv" in params:
        x = _conv(params["quant_conv"], x, dt, padding=0)
    mean, logvar = jnp.split(x, 2, axis=-1)
    return mean, jnp.clip(logvar, -30.0, 20.0)


def sample_latent(key, mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """A draw from the diagonal Gaussian posterior: mean + exp(logvar/2)·ε, ε ~ N(0, I)."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return mean + jnp.exp(0.5 * logvar) * eps


def decode(params: dict, cfg: VAEConfig, latents: jax.Array, dtype=jnp.float32) -> jax.Array:
    """latents: (B, h, w, latent_channels), unscaled -> images (B, h·f, w·f, 3), float32, not
    clipped. `dtype` as in `encode`."""
    if latents.ndim != 4 or latents.shape[-1] != cfg.latent_channels:
        raise MWMError(f"VAE latents must be (B, h, w, {cfg.latent_channels}); got {latents.shape}")
    p, g, dt = params["decoder"], cfg.norm_num_groups, dtype
    z = latents.astype(jnp.float32)
    if "post_quant_conv" in params:
        z = _conv(params["post_quant_conv"], z, dt, padding=0)
    x = _conv(p["conv_in"], z, dt, padding=1)
    x = _mid(p["mid"], x, g, dt)
    for blk in p["up_blocks"]:
        for r in blk["resnets"]:
            x = _resnet(r, x, g, dt)
        if "upsample" in blk:
            # upsample in the operand dtype: the copy it makes is then half the bytes
            x = _conv(blk["upsample"], nn.upsample_nearest2x(x.astype(dt)), dt, padding=1)
    return _conv(p["conv_out"], _gn_silu(p["norm_out"], x, g), dt, padding=1)
