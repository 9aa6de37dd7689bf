"""The evaluation programs' figures, drawn with OpenCV: rollout strips, CEM candidates,
start-frame trajectory plots and top-down maps of the built-in world. Images are RGB uint8."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mwmjax.data.transforms import encode_image
from mwmjax.files import write_bytes

_FONT = cv2.FONT_HERSHEY_SIMPLEX
GREEN, BLUE, RED, GREY, ORANGE = (40, 170, 60), (40, 90, 230), (220, 40, 40), (150, 150, 150), (240, 150, 20)


def _tile(img: np.ndarray, size: int) -> np.ndarray:
    """Upscale a frame (nearest for small ones) to size × size."""
    h, w = img.shape[:2]
    interp = cv2.INTER_NEAREST if max(h, w) < size else cv2.INTER_AREA
    return cv2.resize(img, (size, size), interpolation=interp)


def _label(img: np.ndarray, text: str, y: int | None = None, color=(255, 255, 255)) -> np.ndarray:
    img = np.ascontiguousarray(img)
    scale = max(img.shape[1] / 320.0, 0.35)
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
    y = th + 4 if y is None else y
    cv2.rectangle(img, (0, y - th - 4), (min(tw + 6, img.shape[1]), y + 3), (0, 0, 0), -1)
    cv2.putText(img, text, (3, y), _FONT, scale, color, 1, cv2.LINE_AA)
    return img


def _grid(tiles: list[np.ndarray], ncol: int, pad: int = 2) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    nrow = -(-len(tiles) // ncol)
    out = np.full((nrow * (h + pad) + pad, ncol * (w + pad) + pad, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, ncol)
        out[pad + r * (h + pad): pad + r * (h + pad) + h, pad + c * (w + pad): pad + c * (w + pad) + w] = t
    return out


def rollout_strip(context: np.ndarray, truth: np.ndarray, pred: np.ndarray, labels: Sequence[str], size: int = 128) -> np.ndarray:
    """One sample: the last context frame, then per horizon the true frame (top row) over the
    prediction (bottom row). context (H, W, 3), truth/pred (K, H, W, 3) uint8 -> RGB uint8."""
    top = [_label(_tile(context, size), "context")] + [_label(_tile(t, size), f"true {h}") for t, h in zip(truth, labels)]
    bot = [np.full((size, size, 3), 255, np.uint8)] + [_label(_tile(p, size), f"pred {h}") for p, h in zip(pred, labels)]
    return _grid(top + bot, len(top))


def candidates_figure(goal: np.ndarray, images: np.ndarray, scores: Sequence[float], ranks: Sequence[int] | None = None,
                      size: int = 112, ncol: int = 6) -> np.ndarray:
    """The goal image, then each candidate's predicted terminal frame labelled with its score."""
    tiles = [_label(_tile(goal, size), "GOAL", color=(120, 255, 120))]
    for i, (img, s) in enumerate(zip(images, scores)):
        r = ranks[i] if ranks is not None else i
        tiles.append(_label(_tile(img, size), f"#{r} {s:+.3f}"))
    return _grid(tiles, min(ncol, len(tiles)))


def _polyline(img, pts: np.ndarray, color, thickness: int = 2, dots: bool = False):
    p = np.round(pts).astype(np.int32).reshape(-1, 1, 2)
    if len(p) > 1:
        cv2.polylines(img, [p], False, color, thickness, cv2.LINE_AA)
    if dots:
        for q in p[:, 0]:
            cv2.circle(img, tuple(int(v) for v in q), thickness + 1, color, -1, cv2.LINE_AA)


def _legend(img, items: list[tuple[str, tuple]]):
    for i, (name, col) in enumerate(items):
        y = 16 + 16 * i
        cv2.line(img, (6, y - 4), (24, y - 4), col, 3)
        cv2.putText(img, name, (28, y), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def trajectory_plot(paths: dict[str, np.ndarray], colors: dict[str, tuple], extra: Sequence[np.ndarray] = (),
                    size: int = 320, title: str = "") -> np.ndarray:
    """Start-frame paths (K, 2) (x forward, drawn upwards; y left) with the origin marked;
    `extra` paths (candidates) in light grey underneath."""
    every = list(paths.values()) + list(extra)
    allp = np.concatenate([np.zeros((1, 2))] + [np.asarray(p, np.float64).reshape(-1, 2) for p in every])
    lo, hi = allp.min(0), allp.max(0)
    span = max(float((hi - lo).max()), 1e-6) * 1.15
    mid = (lo + hi) / 2
    img = np.full((size, size, 3), 255, np.uint8)

    def px(p):
        p = np.asarray(p, np.float64).reshape(-1, 2)
        u = (size / 2) - (p[:, 1] - mid[1]) / span * size  # +y (left) drawn to the left
        v = (size / 2) - (p[:, 0] - mid[0]) / span * size  # +x (forward) drawn up
        return np.stack([u, v], -1)

    for p in extra:
        _polyline(img, px(np.concatenate([np.zeros((1, 2)), p])), (210, 210, 210), 1)
    for name, p in paths.items():
        _polyline(img, px(np.concatenate([np.zeros((1, 2)), p])), colors.get(name, GREY), 2, dots=True)
    o = px(np.zeros((1, 2)))[0]
    cv2.circle(img, (int(o[0]), int(o[1])), 5, (0, 0, 0), -1)
    _legend(img, [(k, colors.get(k, GREY)) for k in paths])
    if title:
        cv2.putText(img, title, (6, size - 8), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def topdown_map(world, paths: dict[str, np.ndarray], colors: dict[str, tuple], goal_xy=None, px_per_m: int = 24,
                crop_to: np.ndarray | None = None, margin: float = 1.5, min_size: int = 360) -> np.ndarray:
    """The world's grid from above (+y up, walls dark, 1 m grid lines) with world-frame paths
    (K, 2|3), each starting at a black dot, the goal as a green star and the legend in a band
    on top. With `crop_to` (points (..., 2|3)) only the box around them plus `margin` metres is
    drawn, at a scale that makes it at least `min_size` pixels across."""
    wall = np.asarray(world.wall)
    g = wall.shape[0]
    x0, y0, x1, y1 = 0.0, 0.0, float(g), float(g)
    if crop_to is not None:
        pts = np.asarray(crop_to, np.float64).reshape(-1, np.shape(crop_to)[-1])[:, :2]
        x0, y0 = np.maximum(pts.min(0) - margin, 0.0)
        x1, y1 = np.minimum(pts.max(0) + margin, g)
    ppm = int(max(px_per_m, math.ceil(min_size / max(x1 - x0, y1 - y0, 1e-6))))
    img = np.where(wall[::-1, :, None], np.uint8(60), np.uint8(235)).repeat(3, axis=2)
    img = np.ascontiguousarray(cv2.resize(img, (g * ppm, g * ppm), interpolation=cv2.INTER_NEAREST))
    for k in range(g + 1):
        cv2.line(img, (k * ppm, 0), (k * ppm, g * ppm), (210, 210, 210), 1)
        cv2.line(img, (0, k * ppm), (g * ppm, k * ppm), (210, 210, 210), 1)

    def px(p):
        p = np.asarray(p, np.float64).reshape(-1, np.shape(p)[-1])[:, :2]
        return np.stack([p[:, 0] * ppm, (g - p[:, 1]) * ppm], -1)

    for name, p in paths.items():
        _polyline(img, px(p), colors.get(name, GREY), 2, dots=True)
    for p in paths.values():
        q = px(p)[0]
        cv2.circle(img, (int(q[0]), int(q[1])), 5, (0, 0, 0), -1, cv2.LINE_AA)
    if goal_xy is not None:
        q = px(np.asarray(goal_xy)[None, :2])[0]
        cv2.drawMarker(img, (int(q[0]), int(q[1])), GREEN, cv2.MARKER_STAR, 18, 2)
    img = img[int((g - y1) * ppm):int(math.ceil((g - y0) * ppm)), int(x0 * ppm):int(math.ceil(x1 * ppm))]
    band = np.full((16 * len(paths) + 8, img.shape[1], 3), 255, np.uint8)
    _legend(band, [(k, colors.get(k, GREY)) for k in paths])
    return np.ascontiguousarray(np.concatenate([band, img], axis=0))


def write_png(path, rgb: np.ndarray) -> Path:
    """An RGB uint8 image as a PNG file, atomically."""
    return write_bytes(path, encode_image(rgb, ".png"))
