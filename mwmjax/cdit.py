"""NWM's CDiT denoiser (conditional diffusion transformer with cross-attention to context frames).

Pure `init`/`apply` over a parameter dict whose names follow NWM's state_dict (docs/design.md §2);
the transformer blocks are stacked along a leading `depth` axis and run under `lax.scan`, so a
28-block XL model compiles one block. Latents are NHWC.

Parameter tree (h = hidden, N = tokens per frame, L = Linear {"kernel": (in, out), "bias"}):
    pos_embed (ctx+1, N, h) · x_embedder L(p·p·C, h) · t_embedder/time_embedder {fc1 L(256,h), fc2 L(h,h)}
    y_embedder {x_emb, y_emb, angle_emb} · final_layer {adaLN_modulation L(h,2h), linear L(h, p·p·C_out)}
    [ctx_noise_embedder {fc1 L(256,h), fc2 L(h,h)}, only with cfg.context_noise]
    blocks (leaves stacked (depth, ...)): attn {qkv, proj} · cttn {in_proj, bias_k (h,), bias_v (h,), out_proj}
        · adaLN_modulation L(h, 11h) · mlp {fc1, fc2}
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from mwmjax import config, nn
from mwmjax.errors import MWMError

PRESETS = {
    "CDiT-XL/2": dict(depth=28, hidden_size=1152, num_heads=16, patch_size=2),
    "CDiT-L/2": dict(depth=24, hidden_size=1024, num_heads=16, patch_size=2),
    "CDiT-B/2": dict(depth=12, hidden_size=768, num_heads=12, patch_size=2),
    "CDiT-S/2": dict(depth=12, hidden_size=384, num_heads=6, patch_size=2),
}
FREQ_DIM = 256  # width of the sinusoidal scalar embedding
NOISE_LEVEL_SCALE = 1000.0  # context-noise std -> the scalar embedded (a std of 1 reads like step 1000)


@dataclasses.dataclass(frozen=True)
class CDiTConfig:
    input_size: int = 28
    patch_size: int = 2
    in_channels: int = 4
    hidden_size: int = 1152
    depth: int = 28
    num_heads: int = 16
    mlp_ratio: float = 4.0
    context_size: int = 4
    learn_sigma: bool = True
    dtype: str = "float32"  # compute dtype; parameters stay float32
    # Context-noise conditioning (GameNGen's augmentation, not in NWM): the model also embeds the
    # standard deviation of Gaussian noise added to its context latents, so training can corrupt the
    # context the way its own rollouts will, and inference can say how clean its context is.
    context_noise: bool = False
    context_noise_infer: float = 0.0  # the level WorldModel conditions on at inference (its context is its own output)

    def __post_init__(self):
        if self.dtype not in nn.COMPUTE_DTYPES:
            raise ValueError(f"CDiTConfig.dtype must be one of {sorted(nn.COMPUTE_DTYPES)}, got {self.dtype!r}")
        if self.input_size % self.patch_size:
            raise ValueError(f"input_size {self.input_size} is not a multiple of patch_size {self.patch_size}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if self.context_noise_infer < 0 or (self.context_noise_infer and not self.context_noise):
            raise MWMError(f"model.context_noise_infer={self.context_noise_infer} needs model.context_noise: true "
                           "and a level >= 0")

    @classmethod
    def preset(cls, name: str, **overrides) -> CDiTConfig:
        return cls(**cls.expand({"preset": name, **overrides}))

    @classmethod
    def expand(cls, d: dict) -> dict:
        """A config mapping may name a preset ("preset": "CDiT-XL/2"); its fields come first,
        the mapping's own keys override them."""
        d = dict(d)
        name = d.pop("preset", None)
        if name is None:
            return d
        if name not in PRESETS:
            raise MWMError(f"unknown CDiT preset {name!r}; choose one of {sorted(PRESETS)}")
        return {**PRESETS[name], **d}

    @property
    def out_channels(self) -> int:
        return self.in_channels * 2 if self.learn_sigma else self.in_channels

    @property
    def grid(self) -> int:
        return self.input_size // self.patch_size

    @property
    def num_tokens(self) -> int:
        return self.grid**2

    @property
    def compute_dtype(self):
        return nn.COMPUTE_DTYPES[self.dtype]

    def to_dict(self) -> dict:
        return config.to_dict(self)

    @staticmethod
    def from_dict(d: dict) -> CDiTConfig:
        return config.from_dict(CDiTConfig, d, "model")


# ---------------------------------------------------------------------------- init
def _embedder_init(key, out_dim: int) -> dict:
    k1, k2 = jax.random.split(key)
    return {
        "fc1": nn.linear_init(k1, FREQ_DIM, out_dim, init="normal", std=0.02),
        "fc2": nn.linear_init(k2, out_dim, out_dim, init="normal", std=0.02),
    }


def _block_init(key, cfg: CDiTConfig) -> dict:
    h = cfg.hidden_size
    mh = int(h * cfg.mlp_ratio)
    ks = jax.random.split(key, 6)
    # torch MultiheadAttention: xavier_uniform over the whole (3h, h) in_proj, bias 0; bias_k/v xavier_normal.
    in_proj = {"kernel": nn.xavier_uniform(ks[2], h, 3 * h, shape=(h, 3 * h)), "bias": jnp.zeros((3 * h,))}
    std_kv = math.sqrt(2.0 / (1 + h))  # xavier_normal_ on a (1, 1, h) tensor: fan_in = h, fan_out = 1
    kk, kv = jax.random.split(ks[3])
    return {
        "attn": {"qkv": nn.linear_init(ks[0], h, 3 * h), "proj": nn.linear_init(ks[1], h, h)},
        "cttn": {
            "in_proj": in_proj,
            "bias_k": std_kv * jax.random.normal(kk, (h,)),
            "bias_v": std_kv * jax.random.normal(kv, (h,)),
            "out_proj": nn.linear_init(ks[4], h, h),
        },
        "adaLN_modulation": nn.linear_init(ks[5], h, 11 * h, init="zeros"),
        "mlp": {
            "fc1": nn.linear_init(jax.random.fold_in(ks[4], 1), h, mh),
            "fc2": nn.linear_init(jax.random.fold_in(ks[4], 2), mh, h),
        },
    }


def init(key: jax.Array, cfg: CDiTConfig) -> dict:
    """NWM/DiT initialisation: xavier linears with zero bias, N(0, 0.02) pos_embed and embedder
    MLPs, zero adaLN outputs and final linear (a fresh model outputs zeros)."""
    h, p, c = cfg.hidden_size, cfg.patch_size, cfg.in_channels
    ks = jax.random.split(key, 8)
    blocks = jax.vmap(lambda k: _block_init(k, cfg))(jax.random.split(ks[0], cfg.depth))
    # Patch conv initialised like a Linear over its flattened (C·p·p) input.
    patch_w = nn.xavier_uniform(ks[1], c * p * p, h, shape=(p * p * c, h))
    return {
        "pos_embed": 0.02 * jax.random.normal(ks[2], (cfg.context_size + 1, cfg.num_tokens, h)),
        "x_embedder": {"kernel": patch_w, "bias": jnp.zeros((h,))},
        "t_embedder": _embedder_init(ks[3], h),
        "time_embedder": _embedder_init(ks[4], h),
        "y_embedder": {
            "x_emb": _embedder_init(jax.random.fold_in(ks[5], 0), h // 3),
            "y_emb": _embedder_init(jax.random.fold_in(ks[5], 1), h // 3),
            "angle_emb": _embedder_init(jax.random.fold_in(ks[5], 2), h - 2 * (h // 3)),
        },
        **({"ctx_noise_embedder": _embedder_init(jax.random.fold_in(ks[5], 3), h)} if cfg.context_noise else {}),
        "blocks": blocks,
        "final_layer": {
            "adaLN_modulation": nn.linear_init(ks[6], h, 2 * h, init="zeros"),
            "linear": nn.linear_init(ks[7], h, p * p * cfg.out_channels, init="zeros"),
        },
    }


# ---------------------------------------------------------------------------- pieces
def timestep_embedding(t: jax.Array, dim: int = FREQ_DIM, max_period: float = 10000.0) -> jax.Array:
    """t: (B,) -> (B, dim): cosines first, then sines (DiT's convention), float32."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def _embed_scalar(p: dict, s: jax.Array, dtype) -> jax.Array:
    """Sinusoid -> Linear -> SiLU -> Linear. s: (B,) -> (B, d)."""
    e = timestep_embedding(s).astype(dtype)
    return nn.linear(p["fc2"], nn.silu(nn.linear(p["fc1"], e)))


def patchify(x: jax.Array, p: int) -> jax.Array:
    """(B, H, W, C) -> (B, (H/p)·(W/p), p·p·C), tokens row-major, features in (p, p, C) order."""
    b, hh, ww, c = x.shape
    x = x.reshape(b, hh // p, p, ww // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (hh // p) * (ww // p), p * p * c)


def unpatchify(x: jax.Array, p: int, c: int) -> jax.Array:
    """(B, N, p·p·c) -> (B, H, W, c), the inverse of DiT's unpatchify order (p, q, c)."""
    b, n, _ = x.shape
    g = int(math.isqrt(n))
    x = x.reshape(b, g, g, p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, g * p, g * p, c)


def _self_attention(p: dict, x: jax.Array, num_heads: int) -> jax.Array:
    """x: (B, N, h) -> (B, N, h); q, k, v split from one (h, 3h) matmul, heads by reshape."""
    b, n, h = x.shape
    qkv = nn.linear(p["qkv"], x).reshape(b, n, 3, num_heads, h // num_heads)
    o = nn.dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2])
    return nn.linear(p["proj"], o.reshape(b, n, h))


def _cross_attention(p: dict, query: jax.Array, kv: jax.Array, num_heads: int) -> jax.Array:
    """torch MultiheadAttention(add_bias_kv=True): one learned key/value token appended after projection.

    query: (B, N, h), kv: (B, M, h) -> (B, N, h). Keys and values come from one (h, 2h) matmul
    over the context tokens (the last 2h columns of in_proj), as torch does when key is value.
    """
    b, n, h = query.shape
    m, d = kv.shape[1], h // num_heads
    w, bias = p["in_proj"]["kernel"].astype(query.dtype), p["in_proj"]["bias"].astype(query.dtype)
    q = (nn.matmul(query, w[:, :h]) + bias[:h]).reshape(b, n, num_heads, d)
    kvp = nn.matmul(kv, w[:, h:]) + bias[h:]
    k, v = (
        jnp.concatenate([a, jnp.broadcast_to(extra.astype(a.dtype), (b, 1, h))], axis=1).reshape(b, m + 1, num_heads, d)
        for a, extra in ((kvp[..., :h], p["bias_k"]), (kvp[..., h:], p["bias_v"]))
    )
    o = nn.dot_product_attention(q, k, v)
    return nn.linear(p["out_proj"], o.reshape(b, n, h))


def block_apply(p: dict, cfg: CDiTConfig, x: jax.Array, c: jax.Array, x_cond_ln: jax.Array) -> jax.Array:
    """One CDiT block. x: (B, N, h), c: (B, h), x_cond_ln: (B, ctx·N, h) -> (B, N, h).

    `x_cond_ln` is LN(x_cond): the norm has no affine, so it is the same in every block and
    `apply` computes it once; each block only modulates it.
    """
    mods = jnp.split(nn.linear(p["adaLN_modulation"], nn.silu(c)), 11, axis=-1)
    (shift_msa, scale_msa, gate_msa, shift_cx, scale_cx, shift_ca, scale_ca, gate_ca, shift_mlp, scale_mlp, gate_mlp) = mods
    x = x + gate_msa[:, None] * _self_attention(p["attn"], nn.modulate(nn.layer_norm(x), shift_msa, scale_msa), cfg.num_heads)
    xc = nn.modulate(x_cond_ln, shift_cx, scale_cx)
    q = nn.modulate(nn.layer_norm(x), shift_ca, scale_ca)
    x = x + gate_ca[:, None] * _cross_attention(p["cttn"], q, xc, cfg.num_heads)
    h_in = nn.modulate(nn.layer_norm(x), shift_mlp, scale_mlp)
    hmlp = nn.linear(p["mlp"]["fc2"], nn.gelu_tanh(nn.linear(p["mlp"]["fc1"], h_in)))
    return x + gate_mlp[:, None] * hmlp


def apply(params: dict, cfg: CDiTConfig, x, t, y, x_cond, rel_t, ctx_noise=None) -> jax.Array:
    """The CDiT forward pass.

    x: (B, H, W, C) noisy target latent · t: (B,) original-schedule diffusion step ·
    y: (B, 3) action (dx, dy, dyaw), normalised · x_cond: (B, ctx, H, W, C) context latents ·
    rel_t: (B,) relative time · ctx_noise: (B,) the standard deviation of the noise in x_cond
    (only with cfg.context_noise; None: 0). Returns (B, H, W, C_out) float32 (ε then the variance value v).
    """
    dt = cfg.compute_dtype
    b, ctx = x_cond.shape[:2]
    if ctx != cfg.context_size:
        raise ValueError(f"x_cond has {ctx} context frames but the model was built for {cfg.context_size}")
    p = cfg.patch_size
    pos = params["pos_embed"].astype(dt)
    tok = nn.linear(params["x_embedder"], patchify(x.astype(dt), p)) + pos[ctx]
    cond = nn.linear(params["x_embedder"], patchify(x_cond.reshape(b * ctx, *x_cond.shape[2:]).astype(dt), p))
    cond = (cond.reshape(b, ctx, -1, cfg.hidden_size) + pos[:ctx]).reshape(b, -1, cfg.hidden_size)

    ye = params["y_embedder"]
    y = y.astype(jnp.float32)
    c = (
        _embed_scalar(params["t_embedder"], t, dt)
        + _embed_scalar(params["time_embedder"], rel_t, dt)
        + jnp.concatenate(
            [_embed_scalar(ye["x_emb"], y[:, 0], dt), _embed_scalar(ye["y_emb"], y[:, 1], dt),
             _embed_scalar(ye["angle_emb"], y[:, 2], dt)],
            axis=-1,
        )
    )
    if cfg.context_noise:
        level = jnp.zeros((b,), jnp.float32) if ctx_noise is None else jnp.broadcast_to(ctx_noise, (b,))
        # Scaled as the diffusion step is, so the level's sinusoid spans the same frequencies.
        c = c + _embed_scalar(params["ctx_noise_embedder"], NOISE_LEVEL_SCALE * level, dt)
    elif ctx_noise is not None:
        raise MWMError("ctx_noise given to a model built without context_noise (model.context_noise: false)")

    cond_ln = nn.layer_norm(cond)

    def body(h, bp):
        return block_apply(bp, cfg, h, c, cond_ln), None

    tok, _ = jax.lax.scan(body, tok, params["blocks"])
    fl = params["final_layer"]
    shift, scale = jnp.split(nn.linear(fl["adaLN_modulation"], nn.silu(c)), 2, axis=-1)
    out = nn.linear(fl["linear"], nn.modulate(nn.layer_norm(tok), shift, scale))
    return unpatchify(out, p, cfg.out_channels).astype(jnp.float32)


def inference_noise(cfg: CDiTConfig):
    """The context-noise level a model is told when its context is its own rollout (WorldModel,
    ACC): cfg.context_noise_infer for a context-noise model, None (no such input) otherwise."""
    return jnp.float32(cfg.context_noise_infer) if cfg.context_noise else None


def forward_flops(cfg: CDiTConfig, batch: int = 1) -> float:
    """Analytic FLOPs (2 per multiply-add) of one forward pass: matmuls and attention only."""
    h, n, ctx = cfg.hidden_size, cfg.num_tokens, cfg.context_size
    mh = int(h * cfg.mlp_ratio)
    m = ctx * n + 1  # cross-attention keys incl. the bias token
    per_block = (
        2 * n * h * 3 * h  # qkv
        + 2 * 2 * n * n * h  # self-attn scores and values
        + 2 * n * h * h  # proj
        + 2 * n * h * h + 2 * 2 * ctx * n * h * h  # cross q; k and v over context tokens
        + 2 * 2 * n * m * h  # cross scores and values
        + 2 * n * h * h  # out_proj
        + 2 * 2 * n * h * mh  # mlp
        + 2 * h * 11 * h  # adaLN
    )
    embed = 2 * (ctx + 1) * n * cfg.patch_size**2 * cfg.in_channels * h
    final = 2 * n * h * cfg.patch_size**2 * cfg.out_channels + 2 * h * 2 * h
    return float(batch * (cfg.depth * per_block + embed + final))
