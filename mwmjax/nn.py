"""Pure layers over explicit parameter dicts (NHWC images, (in, out) kernels).

A Linear is {"kernel": (in, out), "bias": (out,)}; a Conv2d is {"kernel": (kh, kw, in, out),
"bias": (out,)} (HWIO). Every layer computes in the dtype of its input and casts float32
parameters to it, so bf16 compute with float32 master weights is the caller's `x.astype(bf16)`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

Params = dict


def num_params(params) -> int:
    """The number of scalars in a parameter tree (of arrays or `jax.ShapeDtypeStruct`s)."""
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(params))


# ---------------------------------------------------------------------------- initialisers
def xavier_uniform(key, fan_in: int, fan_out: int, shape=None, dtype=jnp.float32):
    """torch.nn.init.xavier_uniform_ for a weight of `shape` (default (fan_in, fan_out))."""
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, shape or (fan_in, fan_out), dtype, -limit, limit)


def linear_init(key, fan_in: int, fan_out: int, *, init: str = "xavier", std: float = 0.02) -> Params:
    """A Linear with zero bias; `init` is "xavier", "normal" (N(0, std)), "zeros" or "torch"
    (nn.Linear's default kaiming-uniform(a=√5) weight and uniform bias)."""
    if init == "xavier":
        w = xavier_uniform(key, fan_in, fan_out)
        b = jnp.zeros((fan_out,), jnp.float32)
    elif init == "normal":
        w = std * jax.random.normal(key, (fan_in, fan_out), jnp.float32)
        b = jnp.zeros((fan_out,), jnp.float32)
    elif init == "zeros":
        w = jnp.zeros((fan_in, fan_out), jnp.float32)
        b = jnp.zeros((fan_out,), jnp.float32)
    elif init == "torch":
        kw, kb = jax.random.split(key)
        bound = 1.0 / math.sqrt(fan_in)
        w = jax.random.uniform(kw, (fan_in, fan_out), jnp.float32, -bound, bound)
        b = jax.random.uniform(kb, (fan_out,), jnp.float32, -bound, bound)
    else:
        raise ValueError(f"unknown init {init!r}")
    return {"kernel": w, "bias": b}


def conv_init(key, kh: int, kw: int, cin: int, cout: int) -> Params:
    """nn.Conv2d's default init (kaiming-uniform a=√5 weight, uniform bias), HWIO."""
    k1, k2 = jax.random.split(key)
    fan_in = cin * kh * kw
    bound = 1.0 / math.sqrt(fan_in)
    return {
        "kernel": jax.random.uniform(k1, (kh, kw, cin, cout), jnp.float32, -bound, bound),
        "bias": jax.random.uniform(k2, (cout,), jnp.float32, -bound, bound),
    }


# ---------------------------------------------------------------------------- layers
_LOW_PRECISION = (jnp.bfloat16, jnp.float16)
COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}  # a config's names


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b in a's dtype. Low-precision operands accumulate in float32 and round once: XLA's CPU
    backend then runs the CPU's bf16 matrix units (AMX, AVX512-BF16; several times its float32
    rate), which a bf16 result does not reach; GPUs accumulate in float32 either way."""
    if a.dtype in _LOW_PRECISION:
        return jnp.matmul(a, b, preferred_element_type=jnp.float32).astype(a.dtype)
    return jnp.matmul(a, b)


def einsum(spec: str, a: jax.Array, b: jax.Array, *, out_dtype=None) -> jax.Array:
    """jnp.einsum of two operands with `matmul`'s accumulation rule; out_dtype overrides the
    result's dtype (e.g. float32 logits)."""
    if a.dtype in _LOW_PRECISION:
        return jnp.einsum(spec, a, b, preferred_element_type=jnp.float32).astype(out_dtype or a.dtype)
    return jnp.einsum(spec, a, b).astype(out_dtype or a.dtype)


def linear(p: Params, x: jax.Array) -> jax.Array:
    """x: (..., in) -> (..., out).

    A Linear that `mwmjax.lora.inject` has adapted also carries "lora_A" (in, r), "lora_B"
    (r, out), "lora_scale" (α/r) and optionally "lora_dropout" {"key", "rate"}: the output gains
    scale·B·A·dropout(x) (peft's LoRA), computed unmerged so only A and B need gradients.
    """
    y = matmul(x, p["kernel"].astype(x.dtype))
    if "bias" in p:
        y = y + p["bias"].astype(x.dtype)
    if "lora_A" in p:
        xd = x
        if "lora_dropout" in p:
            rate = p["lora_dropout"]["rate"]
            keep = jax.random.bernoulli(p["lora_dropout"]["key"], 1.0 - rate, x.shape)
            xd = jnp.where(keep, x / (1.0 - rate), 0).astype(x.dtype)
        low = matmul(xd, p["lora_A"].astype(x.dtype))
        y = y + p["lora_scale"].astype(x.dtype) * matmul(low, p["lora_B"].astype(x.dtype))
    return y


# On the CPU a low-precision convolution with at least CPU_CONV_TAPS_MIN_CHANNELS input channels
# runs as one bf16 matmul per kernel tap (float32 accumulation), over bands of output rows whose
# float32 accumulator fits in about CPU_CONV_BAND_BYTES, so a 3×3's nine partial sums stay in
# cache. XLA's own CPU convolution does not reach the bf16 matrix units; a matmul does. With fewer
# input channels a tap's matmul is too thin to beat XLA's convolution, hence the threshold
# (figures: docs/benchmarks.md, "Tokenizers and LPIPS").
CPU_CONV_TAPS_MIN_CHANNELS = 128
CPU_CONV_BAND_BYTES = 2 << 20


def conv2d(p: Params, x: jax.Array, stride: int = 1, padding="SAME") -> jax.Array:
    """x: (B, H, W, Cin) -> (B, H', W', Cout). `padding` is "SAME", "VALID", an int (symmetric)
    or ((top, bottom), (left, right)). Low-precision x accumulates in float32 and rounds once
    (`matmul`'s rule)."""
    if isinstance(padding, int):
        padding = ((padding, padding), (padding, padding))
    w, low = p["kernel"].astype(x.dtype), x.dtype in _LOW_PRECISION
    def xla(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                            preferred_element_type=jnp.float32 if low else None)

    if low and x.shape[-1] >= CPU_CONV_TAPS_MIN_CHANNELS:  # per-tap matmuls on the CPU only (per platform, as above)
        y = jax.lax.platform_dependent(x, w, cpu=lambda x, w: _conv_taps(x, w, stride, padding), default=xla)
    else:
        y = xla(x, w)
    if "bias" in p:
        y = y + p["bias"].astype(y.dtype)
    return y.astype(x.dtype)


def _conv_taps(x, w, stride: int, padding, band_bytes: int | None = None) -> jax.Array:
    """The convolution as Σ over kernel taps (i, j) of x[rows·s + i, cols·s + j] @ w[i, j],
    float32 result; output rows in bands of at most `band_bytes` (default `CPU_CONV_BAND_BYTES`)
    of accumulator, one band after another."""
    kh, kw, _, cout = w.shape
    if isinstance(padding, str):
        padding = jax.lax.padtype_to_pads(x.shape[1:3], (kh, kw), (stride, stride), padding)
    xp = jnp.pad(x, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    b, hp, wp, _ = xp.shape
    ho, wo = (hp - kh) // stride + 1, (wp - kw) // stride + 1

    def band(rows_in, n_rows):  # rows_in: (B, (n_rows - 1)·s + kh, Wp, Cin) -> (B, n_rows, Wo, Cout)
        out = None
        for i in range(kh):
            for j in range(kw):
                tap = jax.lax.slice(rows_in, (0, i, j, 0), (b, i + (n_rows - 1) * stride + 1, j + (wo - 1) * stride + 1,
                                                             rows_in.shape[3]), (1, stride, stride, 1))
                y = jnp.einsum("bhwc,co->bhwo", tap, w[i, j], preferred_element_type=jnp.float32)
                out = y if out is None else out + y
        return out

    budget = CPU_CONV_BAND_BYTES if band_bytes is None else band_bytes
    rows = max(1, min(ho, budget // (4 * b * wo * cout)))
    while ho % rows:  # the largest band that divides the output rows
        rows -= 1
    if rows == ho:
        return band(xp[:, : (ho - 1) * stride + kh], ho)
    span = (rows - 1) * stride + kh
    starts = jnp.arange(ho // rows) * (rows * stride)
    out = jax.lax.map(lambda r0: band(jax.lax.dynamic_slice_in_dim(xp, r0, span, axis=1), rows), starts)
    return jnp.moveaxis(out, 0, 1).reshape(b, ho, wo, cout)


def layer_norm(x: jax.Array, eps: float = 1e-6, scale=None, bias=None) -> jax.Array:
    """LayerNorm over the last axis, statistics in float32."""
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
    y = (xf - mean) * jax.lax.rsqrt(var + eps)
    if scale is not None:
        y = y * scale
    if bias is not None:
        y = y + bias
    return y.astype(x.dtype)


def group_norm(p: Params | None, x: jax.Array, groups: int, eps: float = 1e-6) -> jax.Array:
    """GroupNorm over (H, W, C/groups) of NHWC x, statistics in float32; p = {"scale", "bias"}."""
    b, h, w, c = x.shape
    xf = x.astype(jnp.float32).reshape(b, h, w, groups, c // groups)
    mean = jnp.mean(xf, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=(1, 2, 4), keepdims=True)
    y = ((xf - mean) * jax.lax.rsqrt(var + eps)).reshape(b, h, w, c)
    if p is not None:
        y = y * p["scale"] + p["bias"]
    return y.astype(x.dtype)


def silu(x):
    return x * jax.nn.sigmoid(x)


def gelu_tanh(x):
    return jax.nn.gelu(x, approximate=True)


def modulate(x, shift, scale):
    """adaLN modulation; x: (B, N, h), shift/scale: (B, h)."""
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


# On the CPU, attention runs over groups of (batch · head) rows whose float32 logits fit in about
# this many bytes (about the L2 caches of two cores): written whole, a batch's logits go out to
# memory and back, and at CDiT-S/2 sizes that, not the arithmetic, sets the pace. Grouping changes
# no number (tested against the whole); its timings: docs/benchmarks.md, "Attention in cache-sized
# groups".
CPU_ATTENTION_CHUNK_BYTES = 4 << 20


def dot_product_attention(q, k, v, chunk_bytes: int | None = None) -> jax.Array:
    """softmax(q·kᵀ/√d)·v; q: (B, T, heads, d), k/v: (B, S, heads, d) -> (B, T, heads, d), softmax in float32.

    Heads stay on the third axis, so callers split and merge them with reshapes. On a GPU this is
    `jax.nn.dot_product_attention` (cuDNN's fused attention for bf16/f16 where it applies). On the
    CPU the contractions are written over (B·heads, T, d) rows, in groups whose (T, S) float32
    logits take at most `chunk_bytes` together (default `CPU_ATTENTION_CHUNK_BYTES`, read at trace
    time; one row at least), one group after another: in that order XLA fuses q·kᵀ, the softmax
    and ·v into one kernel whose logits stay in cache (the einsums of
    `jax.nn.dot_product_attention` make it transpose the probabilities first).
    """
    # Chosen per platform when the program is lowered (lax.platform_dependent), not by the tracing
    # host's backend, so one exported program (mwmjax.export) carries the right path for each.
    return jax.lax.platform_dependent(q, k, v, cpu=functools.partial(_cpu_attention, chunk_bytes=chunk_bytes),
                                      cuda=_gpu_attention, rocm=_gpu_attention, default=jax.nn.dot_product_attention)


def cudnn_attention_available() -> bool:
    """Whether this host can trace cuDNN's fused attention: only with a CUDA GPU (and cuDNN) present.
    Elsewhere a program's cuda path is XLA's portable attention."""
    return any(d.platform == "gpu" for d in jax.devices())


def _gpu_attention(q, k, v) -> jax.Array:
    """cuDNN's fused attention for bf16/f16 where it applies and this host can trace it, else XLA's."""
    if q.dtype in (jnp.bfloat16, jnp.float16) and cudnn_attention_available():
        try:
            return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
        except (ValueError, NotImplementedError, RuntimeError):  # shapes or a cuDNN it cannot use
            pass
    return jax.nn.dot_product_attention(q, k, v)


def _cpu_attention(q, k, v, chunk_bytes: int | None = None) -> jax.Array:
    chunk_bytes = CPU_ATTENTION_CHUNK_BYTES if chunk_bytes is None else chunk_bytes
    b, t, h, _ = q.shape
    n, s = b * h, k.shape[1]
    rows = [a.transpose(0, 2, 1, 3).reshape((n,) + a.shape[1:2] + a.shape[3:]) for a in (q, k, v)]
    group = max(1, min(n, chunk_bytes // (4 * t * s)))
    while n % group:  # the largest group size that divides the rows
        group -= 1
    if group == n:
        out = _attention_rows(*rows)
    else:
        out = jax.lax.map(lambda g: _attention_rows(*g), [a.reshape((n // group, group) + a.shape[1:]) for a in rows])
    return out.reshape(b, h, t, v.shape[-1]).transpose(0, 2, 1, 3)


def _attention_rows(q, k, v) -> jax.Array:
    """q: (N, T, d), k/v: (N, S, d) -> (N, T, d), softmax in float32.

    The softmax's division comes after ·v, on (T, d) instead of (T, S): a pass less over the
    logits, forward and backward, since T·d is smaller than T·S whenever the keys outnumber the
    head width (timings: docs/benchmarks.md, "The softmax's division after ·v")."""
    logits = einsum("nqd,nkd->nqk", q * (1.0 / math.sqrt(q.shape[-1])), k, out_dtype=jnp.float32)
    e = jnp.exp(logits - jax.lax.stop_gradient(logits.max(axis=-1, keepdims=True)))  # the max cancels
    out = einsum("nqk,nkd->nqd", e.astype(v.dtype), v, out_dtype=jnp.float32)
    return (out / e.sum(axis=-1, keepdims=True)).astype(v.dtype)


def upsample_nearest2x(x: jax.Array) -> jax.Array:
    """(B, H, W, C) -> (B, 2H, 2W, C)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def avg_pool(x: jax.Array, k: int) -> jax.Array:
    """Non-overlapping k×k average pool of NHWC x."""
    b, h, w, c = x.shape
    return x.reshape(b, h // k, k, w // k, k, c).mean(axis=(2, 4))


def max_pool(x: jax.Array, window: int, stride: int) -> jax.Array:
    """torch MaxPool2d(window, stride) without padding on NHWC x."""
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, window, window, 1), (1, stride, stride, 1), "VALID"
    )
