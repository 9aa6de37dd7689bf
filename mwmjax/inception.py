"""pytorch-fid's FID Inception-v3 in JAX, and FID computed with it: the network's parameter
layout (torch state_dict <-> JAX tree), its forward pass to the 2048-d pool3 features, and
`fid_from_images`, the Fréchet distance (mwmjax.metrics) of two image sets' features. The
weights are the user's: pytorch-fid's `pt_inception-2015-12-05-6726825d.pth`."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import metrics as M
from mwmjax.errors import MWMError

# pytorch-fid's FID Inception-v3 (torchvision Inception3 with FIDInceptionA/C/E_1/E_2 blocks,
# the TF 2015-12-05 graph). Each BasicConv2d is conv (no bias) -> BatchNorm(eps 1e-3) -> ReLU;
# a spec is (cin, cout, (kh, kw), stride, (ph, pw)).
BN_EPS = 1e-3
FID_WEIGHTS_NAME = "pt_inception-2015-12-05-6726825d.pth"
_STEM = [
    ("Conv2d_1a_3x3", (3, 32, (3, 3), 2, (0, 0))),
    ("Conv2d_2a_3x3", (32, 32, (3, 3), 1, (0, 0))),
    ("Conv2d_2b_3x3", (32, 64, (3, 3), 1, (1, 1))),
    "maxpool",
    ("Conv2d_3b_1x1", (64, 80, (1, 1), 1, (0, 0))),
    ("Conv2d_4a_3x3", (80, 192, (3, 3), 1, (0, 0))),
    "maxpool",
]


def _c(cin, cout, k=1, stride=1, pad=0):
    k = (k, k) if isinstance(k, int) else k
    pad = (pad, pad) if isinstance(pad, int) else pad
    return (cin, cout, k, stride, pad)


def _block_a(cin, pool):
    return {"branch1x1": _c(cin, 64), "branch5x5_1": _c(cin, 48), "branch5x5_2": _c(48, 64, 5, pad=2),
            "branch3x3dbl_1": _c(cin, 64), "branch3x3dbl_2": _c(64, 96, 3, pad=1),
            "branch3x3dbl_3": _c(96, 96, 3, pad=1), "branch_pool": _c(cin, pool)}


def _block_b(cin):
    return {"branch3x3": _c(cin, 384, 3, 2), "branch3x3dbl_1": _c(cin, 64),
            "branch3x3dbl_2": _c(64, 96, 3, pad=1), "branch3x3dbl_3": _c(96, 96, 3, 2)}


def _block_c(cin, c7):
    row, col = {"k": (1, 7), "pad": (0, 3)}, {"k": (7, 1), "pad": (3, 0)}
    return {"branch1x1": _c(cin, 192), "branch7x7_1": _c(cin, c7), "branch7x7_2": _c(c7, c7, **row),
            "branch7x7_3": _c(c7, 192, **col), "branch7x7dbl_1": _c(cin, c7),
            "branch7x7dbl_2": _c(c7, c7, **col), "branch7x7dbl_3": _c(c7, c7, **row),
            "branch7x7dbl_4": _c(c7, c7, **col), "branch7x7dbl_5": _c(c7, 192, **row),
            "branch_pool": _c(cin, 192)}


def _block_d(cin):
    return {"branch3x3_1": _c(cin, 192), "branch3x3_2": _c(192, 320, 3, 2), "branch7x7x3_1": _c(cin, 192),
            "branch7x7x3_2": _c(192, 192, (1, 7), pad=(0, 3)), "branch7x7x3_3": _c(192, 192, (7, 1), pad=(3, 0)),
            "branch7x7x3_4": _c(192, 192, 3, 2)}


def _block_e(cin):
    return {"branch1x1": _c(cin, 320), "branch3x3_1": _c(cin, 384), "branch3x3_2a": _c(384, 384, (1, 3), pad=(0, 1)),
            "branch3x3_2b": _c(384, 384, (3, 1), pad=(1, 0)), "branch3x3dbl_1": _c(cin, 448),
            "branch3x3dbl_2": _c(448, 384, 3, pad=1), "branch3x3dbl_3a": _c(384, 384, (1, 3), pad=(0, 1)),
            "branch3x3dbl_3b": _c(384, 384, (3, 1), pad=(1, 0)), "branch_pool": _c(cin, 192)}


# (name, kind, branch specs); kind selects the forward: A, B, C, D, E1 (avg pool), E2 (max pool)
_MIXED = [
    ("Mixed_5b", "A", _block_a(192, 32)), ("Mixed_5c", "A", _block_a(256, 64)), ("Mixed_5d", "A", _block_a(288, 64)),
    ("Mixed_6a", "B", _block_b(288)),
    ("Mixed_6b", "C", _block_c(768, 128)), ("Mixed_6c", "C", _block_c(768, 160)),
    ("Mixed_6d", "C", _block_c(768, 160)), ("Mixed_6e", "C", _block_c(768, 192)),
    ("Mixed_7a", "D", _block_d(768)),
    ("Mixed_7b", "E1", _block_e(1280)), ("Mixed_7c", "E2", _block_e(2048)),
]
# The 1008-way classifier is in the weights file but not needed for pool3 features.
_UNUSED = {"fc.weight": (1008, 2048), "fc.bias": (1008,)}


def _conv_specs() -> list[tuple[tuple[str, ...], tuple]]:
    """Every BasicConv2d as (path, spec), in torch order."""
    out = [((name,), spec) for name, spec in (s for s in _STEM if s != "maxpool")]
    for name, _, branches in _MIXED:
        out += [((name, b), spec) for b, spec in branches.items()]
    return out


def inception_state_dict_spec() -> dict[str, tuple[int, ...]]:
    """pytorch-fid's FID Inception state_dict: torch key -> torch shape (fc included)."""
    spec: dict[str, tuple[int, ...]] = {}
    for path, (cin, cout, (kh, kw), _, _) in _conv_specs():
        p = ".".join(path)
        spec[f"{p}.conv.weight"] = (cout, cin, kh, kw)
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            spec[f"{p}.bn.{leaf}"] = (cout,)
    spec.update(_UNUSED)
    return spec


def _set(tree: dict, path: tuple[str, ...], value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def init_inception(key) -> dict:
    """Random parameters with the real structure (He-normal convs, identity BatchNorm), for
    tests and shape checks only — FID needs the real weights."""
    specs = _conv_specs()
    sizes = [kh * kw * cin * cout for _, (cin, cout, (kh, kw), _, _) in specs]
    # one draw for all kernels, cut on the host: a draw per shape would compile 94 times
    flat = np.asarray(jax.random.normal(key, (sum(sizes),), jnp.float32))
    params: dict = {}
    offset = 0
    for size, (path, (cin, cout, (kh, kw), _, _)) in zip(sizes, specs):
        kernel = flat[offset:offset + size].reshape(kh, kw, cin, cout) * math.sqrt(2.0 / (cin * kh * kw))
        offset += size
        _set(params, path, {
            "conv": {"kernel": jnp.asarray(kernel)},
            "bn": {"scale": jnp.ones((cout,)), "bias": jnp.zeros((cout,)),
                   "mean": jnp.zeros((cout,)), "var": jnp.ones((cout,))},
        })
    return params


_BN_NAMES = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}


def inception_params_from_state_dict(sd: dict, source: str = "state_dict") -> dict:
    """Map pytorch-fid's torch state_dict (dict of numpy arrays, torch names and layouts) to the
    JAX parameter tree: conv OIHW -> HWIO, bn.{weight,bias,running_mean,running_var} ->
    bn.{scale,bias,mean,var}; fc.* and num_batches_tracked are ignored."""
    spec = inception_state_dict_spec()
    keys = {k for k in sd if not k.endswith("num_batches_tracked")}
    missing = sorted(set(spec) - keys)
    unexpected = sorted(keys - set(spec))
    if missing or unexpected:
        raise MWMError(
            f"{source} is not pytorch-fid's FID Inception ({FID_WEIGHTS_NAME}): "
            f"{len(missing)} missing keys {missing[:3]}, {len(unexpected)} unexpected keys {unexpected[:3]}"
        )
    params: dict = {}
    for k, shape in spec.items():
        a = np.asarray(sd[k])
        if tuple(a.shape) != shape:
            raise MWMError(f"{source}: {k} has shape {tuple(a.shape)}, pytorch-fid's Inception has {shape}")
        if k in _UNUSED:
            continue
        *path, module, leaf = k.split(".")
        if module == "conv":
            _set(params, (*path, "conv", "kernel"), jnp.asarray(a.transpose(2, 3, 1, 0), jnp.float32))
        else:
            _set(params, (*path, "bn", _BN_NAMES[leaf]), jnp.asarray(a, jnp.float32))
    return params


def load_inception(path: str | Path, strict: bool = True) -> dict:
    """Read pytorch-fid's `pt_inception-2015-12-05-6726825d.pth` into JAX parameters. strict:
    refuse a pickle naming a global outside `load_torch`'s allow-list."""
    path = Path(path)
    if not path.is_file():
        raise MWMError(f"Inception weights {path} not found: pass the path of pytorch-fid's {FID_WEIGHTS_NAME}")
    from mwmjax.checkpoints import load_torch

    return inception_params_from_state_dict(load_torch(path, strict=strict), str(path))


def _bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """torch F.interpolate(mode='bilinear', align_corners=False, antialias=False) along one
    axis as an (n_out, n_in) matrix: src = (dst + 0.5)·n_in/n_out - 0.5, clamped at 0."""
    m = np.zeros((n_out, n_in), np.float64)
    src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = src - i0
    np.add.at(m, (np.arange(n_out), i0), 1.0 - lam)
    np.add.at(m, (np.arange(n_out), i1), lam)
    return m


def resize_bilinear(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """(B, H, W, C) -> (B, h, w, C), torch bilinear with align_corners=False, no antialiasing."""
    mh = jnp.asarray(_bilinear_matrix(x.shape[1], hw[0]), jnp.float32)
    mw = jnp.asarray(_bilinear_matrix(x.shape[2], hw[1]), jnp.float32)
    hp = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,bhwc->bowc", mh, x, precision=hp)
    return jnp.einsum("pw,bowc->bopc", mw, x, precision=hp)


def _basic_conv(p: dict, spec: tuple, x: jax.Array) -> jax.Array:
    _, _, _, stride, (ph, pw) = spec
    y = jax.lax.conv_general_dilated(x, p["conv"]["kernel"], (stride, stride), ((ph, ph), (pw, pw)),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    bn = p["bn"]
    y = (y - bn["mean"]) * (bn["scale"] * jax.lax.rsqrt(bn["var"] + BN_EPS)) + bn["bias"]
    return jax.nn.relu(y)


def _max_pool(x, k=3, stride=2, pad=0):
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, k, k, 1), (1, stride, stride, 1),
                                 ((0, 0), (pad, pad), (pad, pad), (0, 0)))


def _avg_pool_exclude_pad(x):
    """avg_pool2d(3, stride 1, padding 1, count_include_pad=False) — TF's average pool."""
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    s = jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), pad)
    n = jax.lax.reduce_window(jnp.ones(x.shape[1:3], x.dtype)[None, :, :, None], 0.0, jax.lax.add,
                              (1, 3, 3, 1), (1, 1, 1, 1), pad)
    return s / n


def _mixed(p: dict, kind: str, spec: dict, x: jax.Array) -> jax.Array:
    f = lambda name, h: _basic_conv(p[name], spec[name], h)
    if kind == "A":
        return jnp.concatenate([
            f("branch1x1", x),
            f("branch5x5_2", f("branch5x5_1", x)),
            f("branch3x3dbl_3", f("branch3x3dbl_2", f("branch3x3dbl_1", x))),
            f("branch_pool", _avg_pool_exclude_pad(x)),
        ], axis=-1)
    if kind == "B":
        return jnp.concatenate([
            f("branch3x3", x),
            f("branch3x3dbl_3", f("branch3x3dbl_2", f("branch3x3dbl_1", x))),
            _max_pool(x),
        ], axis=-1)
    if kind == "C":
        b7 = f("branch7x7_3", f("branch7x7_2", f("branch7x7_1", x)))
        d = x
        for i in range(1, 6):
            d = f(f"branch7x7dbl_{i}", d)
        return jnp.concatenate([f("branch1x1", x), b7, d, f("branch_pool", _avg_pool_exclude_pad(x))], axis=-1)
    if kind == "D":
        return jnp.concatenate([
            f("branch3x3_2", f("branch3x3_1", x)),
            f("branch7x7x3_4", f("branch7x7x3_3", f("branch7x7x3_2", f("branch7x7x3_1", x)))),
            _max_pool(x),
        ], axis=-1)
    # E: FIDInceptionE_1 average-pools (excluding padding), FIDInceptionE_2 max-pools.
    b3 = f("branch3x3_1", x)
    d = f("branch3x3dbl_2", f("branch3x3dbl_1", x))
    pooled = _avg_pool_exclude_pad(x) if kind == "E1" else _max_pool(x, 3, 1, 1)
    return jnp.concatenate([
        f("branch1x1", x),
        f("branch3x3_2a", b3), f("branch3x3_2b", b3),
        f("branch3x3dbl_3a", d), f("branch3x3dbl_3b", d),
        f("branch_pool", pooled),
    ], axis=-1)


def inception_features(params: dict, images, *, input_range: str = "[-1,1]", size: int = 299) -> jax.Array:
    """pytorch-fid's 2048-d pool3 features. images: (B, H, W, 3) -> (B, 2048) float32.

    As InceptionV3(resize_input=True, normalize_input=True): images mapped to [0, 1], resized to
    size×size bilinearly (torch, align_corners=False), scaled to [-1, 1], then the network and a
    global average pool. `size` is 299 for FID; smaller (>= 75) only for quick tests."""
    x = M.to_unit(images, input_range)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise MWMError(f"Inception features need (B, H, W, 3) RGB images, got shape {x.shape}")
    x = 2.0 * resize_bilinear(x, (size, size)) - 1.0
    for item in _STEM:
        x = _max_pool(x) if item == "maxpool" else _basic_conv(params[item[0]], item[1], x)
    for name, kind, spec in _MIXED:
        x = _mixed(params[name], kind, spec, x)
    return jnp.mean(x, axis=(1, 2))


_features_jit = jax.jit(inception_features, static_argnames=("input_range", "size"))


def _batched_features(params, images, batch_size: int, input_range: str, size: int) -> np.ndarray:
    images = np.asarray(images)
    out = []
    for s in range(0, len(images), batch_size):
        chunk = images[s:s + batch_size]
        n = len(chunk)
        if n < batch_size and len(images) > batch_size:  # pad so every call reuses one compilation
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch_size - n, axis=0)])
        feats = _features_jit(params, jnp.asarray(chunk), input_range=input_range, size=size)
        out.append(np.asarray(feats, np.float64)[:n])
    return np.concatenate(out)


def fid_unavailable(reason: str) -> dict:
    return {"fid": None, "reason": reason}


def fid_from_images(images_a, images_b, *, params: dict | None = None, weights: str | Path | None = None,
                    batch_size: int = 50, input_range: str = "[-1,1]", size: int = 299) -> dict:
    """FID between two image sets with pytorch-fid's Inception features and Fréchet distance.

    images_a: (N, H, W, 3), images_b: (M, H', W', 3). Weights come from `params` (a tree from
    load_inception / inception_params_from_state_dict) or the `weights` file path. Returns
    {"fid": float, "n_a": N, "n_b": M}, or {"fid": None, "reason": ...} when it cannot be
    computed (no weights given, fewer than 2 images in a set). A `weights` path that does not
    exist raises MWMError. pytorch-fid reads 8-bit image files: quantise first to match it."""
    if params is None and weights is None:
        return fid_unavailable(f"no Inception weights: pass --inception-weights PATH (pytorch-fid's {FID_WEIGHTS_NAME})")
    na, nb = len(images_a), len(images_b)
    if min(na, nb) < 2:
        return fid_unavailable(f"FID needs at least 2 images per set, got {na} and {nb}")
    if params is None:
        params = load_inception(weights)
    fa = _batched_features(params, images_a, batch_size, input_range, size)
    fb = _batched_features(params, images_b, batch_size, input_range, size)
    return {"fid": M.frechet_distance(*M.feature_stats(fa), *M.feature_stats(fb)), "n_a": na, "n_b": nb}
