"""The paper's metrics: trajectory (ATE/RPE as evo), navigation (SR, NE), image (PSNR, SSIM,
per-horizon summaries) and the Fréchet distance of feature sets (FID's, with the Inception
network of mwmjax.inception).

No evo, scipy, torch or torchmetrics: trajectory and Fréchet maths is float64 numpy, image
maths is JAX. Images are NHWC; `input_range` says how their values are scaled: "[-1,1]" (the
library's convention, default), "[0,1]" or "[0,255]".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.errors import MWMError
from mwmjax.geometry import wrap_angle

INPUT_RANGES = ("[-1,1]", "[0,1]", "[0,255]")


def to_unit(x, input_range: str) -> jax.Array:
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


# ============================================================================ image metrics
# 8-bit frames cannot be compared more finely than their quantisation step q = 1/255 (of the data
# range): uniform rounding error has MSE q²/12, i.e. PSNR 10·log10(12·255²) ≈ 58.9 dB. Capping
# there keeps identical frames (a robot standing still, copied) finite in a mean.
PSNR_CAP_DB = 10.0 * math.log10(12.0 * 255.0**2)


def psnr(a, b, *, input_range: str = "[-1,1]", max_db: float | None = None) -> jax.Array:
    """Peak signal-to-noise ratio per image in dB, with the data range of `input_range`
    (identical images give inf, or `max_db` when given, e.g. PSNR_CAP_DB). a, b: (B, H, W, C) -> (B,)."""
    x, y = to_unit(a, input_range), to_unit(b, input_range)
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
    x, y = to_unit(a, input_range), to_unit(b, input_range)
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
            a1, b1 = to_unit(a, input_range) * 2 - 1, to_unit(b, input_range) * 2 - 1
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
