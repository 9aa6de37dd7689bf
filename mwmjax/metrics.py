"""The paper's metrics: trajectory (ATE/RPE as evo), navigation (SR, NE), image (PSNR, SSIM,
per-horizon summaries) and distribution (FID with pytorch-fid's Inception) metrics.

No evo, scipy, torch or torchmetrics: trajectory and Fréchet maths is float64 numpy, image
maths is JAX. Images are NHWC; `input_range` says how their values are scaled: "[-1,1]" (the
library's convention, default), "[0,1]" or "[0,255]".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.errors import MWMError
from mwmjax.geometry import wrap_angle

INPUT_RANGES = ("[-1,1]", "[0,1]", "[0,255]")


def _to_unit(x, input_range: str) -> jax.Array:
    """Map images in `input_range` to [0, 1] float32."""
    x = jnp.asarray(x, jnp.float32)
    if input_range == "[-1,1]":
        return (x + 1.0) * 0.5
    if input_range == "[0,1]":
        return x
    if input_range == "[0,255]":
        return x / 255.0
    raise MWMError(f"unknown input_range {input_range!r}: use one of {', '.join(INPUT_RANGES)}")


# ============================================================================ trajectories
def _xyz(x, name: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim < 2 or x.shape[-1] not in (2, 3):
        raise MWMError(f"{name} must be (..., T, 2) xy or (..., T, 3) xyz positions, got shape {x.shape}")
    if x.shape[-1] == 2:  # evo poses get z = 0
        x = np.concatenate([x, np.zeros(x.shape[:-1] + (1,))], axis=-1)
    return x


def _pair_check(gt, pred):
    g, p = _xyz(gt, "gt"), _xyz(pred, "pred")
    if g.shape != p.shape:
        raise MWMError(f"gt and pred trajectories differ in shape: {g.shape} vs {p.shape}")
    return g, p


def _rmse(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(e), axis=-1))


def ate(gt, pred) -> np.ndarray:
    """Absolute trajectory error as NWM calls evo: APE of the translation part, no alignment, no
    scale correction, RMSE over frames. gt, pred: (..., T, 2|3) -> (...,) float64.

    The APE translation error of Q⁻¹P has norm ‖p - q‖ whatever the orientations are."""
    g, p = _pair_check(gt, pred)
    return _rmse(np.linalg.norm(p - g, axis=-1))


def _pairs(t: int, delta: int, all_pairs: bool) -> tuple[np.ndarray, np.ndarray]:
    """evo's filter_pairs_by_index: (i, i+delta) for every i, or consecutive ids of range(0, T, delta)."""
    if all_pairs:
        i = np.arange(0, t - delta)
        return i, i + delta
    ids = np.arange(0, t, delta)
    return ids[:-1], ids[1:]


def _rot_z(yaw: np.ndarray) -> np.ndarray:
    """(...,) yaw -> (..., 3, 3) rotation about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rpe(gt, pred, delta: int = 1, *, all_pairs: bool = False, gt_yaw=None, pred_yaw=None) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose error as NWM calls evo (delta in frames, no alignment): for each pose pair
    (i, j) the error E = (Q_i⁻¹Q_j)⁻¹(P_i⁻¹P_j); returns (RMSE of ‖trans(E)‖, RMSE of the
    rotation angle of E in degrees — evo's PoseRelation.rotation_angle_deg).

    gt, pred: (..., T, 2|3) positions -> two (...,) float64 arrays. Orientations are identity
    (as NWM's planning eval builds its poses, so the rotation error is 0) unless yaw angles
    gt_yaw, pred_yaw: (..., T) radians are given. With delta=1 consecutive and all-pairs
    relations coincide; `all_pairs` matters only for delta > 1 (evo's default is False)."""
    g, p = _pair_check(gt, pred)
    if delta < 1:
        raise MWMError(f"rpe delta must be >= 1 frame, got {delta}")
    t = g.shape[-2]
    i, j = _pairs(t, delta, all_pairs)
    if len(i) == 0:
        raise MWMError(f"rpe needs more than delta={delta} frames, trajectories have {t}")
    dq = g[..., j, :] - g[..., i, :]
    dp = p[..., j, :] - p[..., i, :]
    if (gt_yaw is None) != (pred_yaw is None):
        raise MWMError("rpe: give both gt_yaw and pred_yaw, or neither (identity orientations)")
    if gt_yaw is None:
        return _rmse(np.linalg.norm(dp - dq, axis=-1)), np.zeros(g.shape[:-2])
    gy, py = np.asarray(gt_yaw, np.float64), np.asarray(pred_yaw, np.float64)
    if gy.shape != g.shape[:-1] or py.shape != g.shape[:-1]:
        raise MWMError(f"yaw arrays must be {g.shape[:-1]}, got {gy.shape} and {py.shape}")
    # trans(E) = R_rel_q^T (t_rel_p - t_rel_q); the outer rotation keeps the norm.
    tq = np.einsum("...ba,...b->...a", _rot_z(gy[..., i]), dq)
    tp = np.einsum("...ba,...b->...a", _rot_z(py[..., i]), dp)
    ang = (py[..., j] - py[..., i]) - (gy[..., j] - gy[..., i])
    ang = np.abs(wrap_angle(ang))
    return _rmse(np.linalg.norm(tp - tq, axis=-1)), _rmse(np.degrees(ang))


# ============================================================================ navigation
def navigation_error(final_pos, goal_pos) -> np.ndarray:
    """Euclidean distance from each episode's final position to its goal.
    final_pos, goal_pos: (N, D) -> (N,) float64 (average it for the paper's NE)."""
    f, g = np.asarray(final_pos, np.float64), np.asarray(goal_pos, np.float64)
    if f.shape != g.shape:
        raise MWMError(f"final and goal positions differ in shape: {f.shape} vs {g.shape}")
    return np.linalg.norm(f - g, axis=-1)


def success_rate(final_pos, goal_pos, radius: float) -> float:
    """Fraction of episodes ending within `radius` (inclusive) of the goal. (N, D) inputs."""
    d = navigation_error(final_pos, goal_pos)
    if d.size == 0:
        raise MWMError("success_rate needs at least one episode")
    return float(np.mean(d <= radius))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (z = 1.96: 95 %)."""
    if n <= 0:
        raise MWMError("wilson_interval needs n >= 1 episodes")
    if not 0 <= successes <= n:
        raise MWMError(f"successes must be in [0, n={n}], got {successes}")
    phat = successes / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact bounds, free of round-off
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


# ============================================================================ image metrics
# 8-bit frames cannot be compared more finely than their quantisation step q = 1/255 (of the data
# range): uniform rounding error has MSE q²/12, i.e. PSNR 10·log10(12·255²) ≈ 58.9 dB. Capping
# there keeps identical frames (a robot standing still, copied) finite in a mean.
PSNR_CAP_DB = 10.0 * math.log10(12.0 * 255.0**2)


def psnr(a, b, *, input_range: str = "[-1,1]", max_db: float | None = None) -> jax.Array:
    """Peak signal-to-noise ratio per image in dB, with the data range of `input_range`
    (identical images give inf, or `max_db` when given, e.g. PSNR_CAP_DB). a, b: (B, H, W, C) -> (B,)."""
    x, y = _to_unit(a, input_range), _to_unit(b, input_range)
    mse = jnp.mean(jnp.square(x - y), axis=(1, 2, 3))
    db = 10.0 * jnp.log10(1.0 / mse)
    return db if max_db is None else jnp.minimum(db, max_db)


def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    """Normalised 1-D Gaussian taps (skimage's truncate=3.5 at σ=1.5 and torchmetrics' 11)."""
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _filter_valid(x: jax.Array, w: np.ndarray) -> jax.Array:
    """Separable depthwise Gaussian filter, valid region only. x: (B, H, W, K)."""
    k = x.shape[-1]
    taps = jnp.asarray(w, jnp.float32)
    dn = ("NHWC", "HWIO", "NHWC")
    kh = jnp.tile(taps.reshape(-1, 1, 1, 1), (1, 1, 1, k))
    kw = jnp.tile(taps.reshape(1, -1, 1, 1), (1, 1, 1, k))
    x = jax.lax.conv_general_dilated(x, kh, (1, 1), "VALID", dimension_numbers=dn, feature_group_count=k,
                                     precision=jax.lax.Precision.HIGHEST)
    return jax.lax.conv_general_dilated(x, kw, (1, 1), "VALID", dimension_numbers=dn, feature_group_count=k,
                                        precision=jax.lax.Precision.HIGHEST)


def ssim(a, b, *, input_range: str = "[-1,1]", win_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> jax.Array:
    """Structural similarity per image, Wang et al.'s recipe as skimage (gaussian_weights=True,
    sigma=1.5, use_sample_covariance=False) and torchmetrics compute it: an 11×11 Gaussian window
    (σ 1.5), C1 = (K1·L)², C2 = (K2·L)², the SSIM map averaged over the pixels whose window lies
    inside the image and over channels. a, b: (B, H, W, C) -> (B,).

    Images are first mapped to [0, 1] (L = 1), so the value equals skimage/torchmetrics on uint8
    or [0, 1] images; SSIM's luminance term is not shift invariant, so feeding [-1, 1] values
    directly with L = 2 would give a different number."""
    x, y = _to_unit(a, input_range), _to_unit(b, input_range)
    if x.shape != y.shape or x.ndim != 4:
        raise MWMError(f"ssim needs two (B, H, W, C) batches of one shape, got {x.shape} and {y.shape}")
    if min(x.shape[1:3]) < win_size:
        raise MWMError(f"ssim needs images of at least {win_size}×{win_size} pixels, got {x.shape[1:3]}")
    c = x.shape[-1]
    # Second moments of values shifted by a per-image constant (exact maths, less float32
    # cancellation in E[x²] - E[x]²); the shift is added back for the luminance term.
    shift = 0.5 * (jnp.mean(x, axis=(1, 2), keepdims=True) + jnp.mean(y, axis=(1, 2), keepdims=True))
    xs, ys = x - shift, y - shift
    moments = _filter_valid(jnp.concatenate([xs, ys, xs * xs, ys * ys, xs * ys], axis=-1), gaussian_window(win_size, sigma))
    ux, uy, uxx, uyy, uxy = (moments[..., i * c:(i + 1) * c] for i in range(5))
    vx, vy, vxy = uxx - ux * ux, uyy - uy * uy, uxy - ux * uy
    ux, uy = ux + shift, uy + shift
    c1, c2 = k1 ** 2, k2 ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return jnp.mean(s, axis=(1, 2, 3))


def horizon_metrics(pred, truth, horizons: Sequence[int], *, lpips_fn: Callable | None = None,
                    input_range: str = "[-1,1]") -> dict:
    """Per-horizon means of PSNR, SSIM and (if `lpips_fn` is given) LPIPS for a rollout.

    pred, truth: (B, T, H, W, C); horizons: indices into T (0 = the first predicted frame);
    lpips_fn(a, b) -> (B,) takes NHWC images in [-1, 1] (e.g. a partial of mwmjax.lpips.lpips).
    Returns {"psnr": {h: mean}, "ssim": {h: mean}[, "lpips": {h: mean}]} of Python floats."""
    pred, truth = jnp.asarray(pred), jnp.asarray(truth)
    if pred.shape != truth.shape or pred.ndim != 5:
        raise MWMError(f"horizon_metrics needs (B, T, H, W, C) pred and truth of one shape, got {pred.shape} and {truth.shape}")
    t = pred.shape[1]
    bad = [h for h in horizons if not -t <= h < t]
    if bad:
        raise MWMError(f"horizons {bad} are outside the {t} predicted frames (indices 0..{t - 1})")
    out: dict = {"psnr": {}, "ssim": {}}
    if lpips_fn is not None:
        out["lpips"] = {}
    for h in horizons:
        a, b = pred[:, h], truth[:, h]
        out["psnr"][h] = float(jnp.mean(psnr(a, b, input_range=input_range)))
        out["ssim"][h] = float(jnp.mean(ssim(a, b, input_range=input_range)))
        if lpips_fn is not None:
            a1, b1 = _to_unit(a, input_range) * 2 - 1, _to_unit(b, input_range) * 2 - 1
            out["lpips"][h] = float(jnp.mean(jnp.asarray(lpips_fn(a1, b1))))
    return out


def dreamsim(*_args, **_kwargs) -> dict:
    """DreamSim is not available in mwmjax: always the structured "unavailable" result."""
    return {
        "dreamsim": None,
        "reason": "DreamSim is not implemented in mwmjax (it needs the DINO/CLIP/OpenCLIP ViT ensemble "
        "and its weights); compute it with the dreamsim package on saved frames",
    }


# ============================================================================ Fréchet distance
def feature_stats(feats) -> tuple[np.ndarray, np.ndarray]:
    """(mean, covariance) of features as pytorch-fid: np.mean(axis=0), np.cov(rowvar=False).
    feats: (N, D) -> (D,), (D, D) float64."""
    f = np.asarray(feats, np.float64)
    if f.ndim != 2 or f.shape[0] < 2:
        raise MWMError(f"feature_stats needs (N, D) features with N >= 2, got shape {f.shape}")
    return f.mean(axis=0), np.cov(f, rowvar=False)


def _psd_sqrt(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(a)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """pytorch-fid's calculate_frechet_distance: ‖μ1-μ2‖² + Tr(Σ1) + Tr(Σ2) - 2·Tr(√(Σ1Σ2)).

    Tr √(Σ1Σ2) is the sum of the square roots of the eigenvalues of Σ1Σ2, which for symmetric
    PSD Σ1 equal those of the symmetric PSD √Σ1·Σ2·√Σ1, taken by eigh in float64. Round-off
    eigenvalues below 0 count as 0 — what pytorch-fid's `.real` of scipy's sqrtm does with them.
    This is finite for every PSD pair, so pytorch-fid's eps·I retry for a singular product
    (which perturbs the value by O(eps)) is never needed and not applied."""
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != mu1.shape * 2:
        raise MWMError(f"frechet_distance: means {mu1.shape}, {mu2.shape} and covariances {s1.shape}, {s2.shape} do not match")
    for name, s in (("sigma1", s1), ("sigma2", s2)):
        if not np.all(np.isfinite(s)) or not np.allclose(s, s.T, rtol=1e-10, atol=1e-12):
            raise MWMError(f"frechet_distance: {name} must be a finite symmetric covariance matrix")
    r = _psd_sqrt(s1)
    m = r @ s2 @ r
    eig = np.linalg.eigvalsh(0.5 * (m + m.T))
    tr_covmean = np.sum(np.sqrt(np.clip(eig, 0.0, None)))
    diff = mu1 - mu2
    return float(diff.dot(diff) + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)


# ============================================================================ FID Inception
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
    x = _to_unit(images, input_range)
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
    return {"fid": frechet_distance(*feature_stats(fa), *feature_stats(fb)), "n_a": na, "n_b": nb}
