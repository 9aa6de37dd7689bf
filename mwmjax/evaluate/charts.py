"""Line charts drawn with opencv (no plotting library): axes with round-number ticks, one line
per series, a legend and a title; `panels` tiles several charts into one image.

Images are (H, W, 3) uint8 RGB, as `figures.write_png` takes them.
"""

from __future__ import annotations

import math

import numpy as np

# distinguishable on white, in RGB
PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About n round values (1, 2 or 5 × 10^k apart) covering [lo, hi] up to 1e-9 of their spacing
    (a bound within that of a tick is on it: float noise in the data adds no tick)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"tick range must be finite, got [{lo}, {hi}]")
    if hi <= lo:
        lo, hi = lo - 0.5 * (abs(lo) or 1.0), hi + 0.5 * (abs(hi) or 1.0)
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    a, b = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)  # the tolerance keeps float noise out
    return [round(i * step, 12) for i in range(a, max(b, a + 1) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.3g}" if v != 0 else "0"


def line_chart(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str = "step", ylabel: str = "",
               size: tuple[int, int] = (640, 400), log_y: bool = False) -> np.ndarray:
    """One chart of `series` {name: (x (N,), y (N,))}; non-finite points (and, with log_y, points
    ≤ 0) are left out, splitting a line where they were. (H, W, 3) uint8 RGB, size = (W, H)."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 64, 16, 34, 42
    pts = {k: (np.asarray(x, np.float64), np.asarray(y, np.float64)) for k, (x, y) in series.items()}
    ty = (lambda v: np.log10(v)) if log_y else (lambda v: v)
    ok = {k: np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True) for k, (x, y) in pts.items()}
    xs = np.concatenate([x[ok[k]] for k, (x, _) in pts.items()] or [np.zeros(0)])
    ys = np.concatenate([ty(y[ok[k]]) for k, (_, y) in pts.items()] or [np.zeros(0)])
    cv2.putText(img, title, (left, 22), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if xs.size == 0:
        cv2.putText(img, "no finite values", (left + 10, h // 2), FONT, 0.5, (120, 120, 120), 1, cv2.LINE_AA)
        return img
    xt, yt = nice_ticks(float(xs.min()), float(xs.max())), nice_ticks(float(ys.min()), float(ys.max()))
    x0, x1, y0, y1 = xt[0], xt[-1], yt[0], yt[-1]
    px = lambda v: left + (v - x0) / (x1 - x0) * (w - left - right)  # noqa: E731
    py = lambda v: h - bottom - (v - y0) / (y1 - y0) * (h - top - bottom)  # noqa: E731
    for t in xt:
        cv2.line(img, (int(px(t)), top), (int(px(t)), h - bottom), (230, 230, 230), 1)
        cv2.putText(img, _fmt(t), (int(px(t)) - 12, h - bottom + 16), FONT, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    for t in yt:
        cv2.line(img, (left, int(py(t))), (w - right, int(py(t))), (230, 230, 230), 1)
        label = _fmt(10 ** t) if log_y else _fmt(t)
        cv2.putText(img, label, (4, int(py(t)) + 4), FONT, 0.38, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    cv2.putText(img, xlabel, (w // 2 - 15, h - 8), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if ylabel or log_y:
        cv2.putText(img, (ylabel + " (log scale)" if log_y else ylabel).strip(), (left + 4, top + 14), FONT, 0.38,
                    (90, 90, 90), 1, cv2.LINE_AA)
    for i, (name, (x, y)) in enumerate(pts.items()):
        color = PALETTE[i % len(PALETTE)][::-1]  # drawn on BGR, returned as RGB below
        good = ok[name]
        # one polyline per run of consecutive drawable points
        edges = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            line = np.stack([px(x[a:b]), py(ty(y[a:b]))], -1).round().astype(np.int32)
            if len(line) == 1:
                cv2.circle(img, tuple(int(v) for v in line[0]), 2, color, -1, cv2.LINE_AA)
            cv2.polylines(img, [line], False, color, 2, cv2.LINE_AA)
    names = list(pts)
    lw = max(cv2.getTextSize(n, FONT, 0.4, 1)[0][0] for n in names) + 34
    lx, ly = w - right - lw - 6, top + 6
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + 16 * len(names) + 6), (255, 255, 255), -1)
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + 16 * len(names) + 6), (160, 160, 160), 1)
    for i, n in enumerate(names):
        color = PALETTE[i % len(PALETTE)][::-1]
        cy = ly + 14 + 16 * i
        cv2.line(img, (lx + 6, cy - 4), (lx + 24, cy - 4), color, 2, cv2.LINE_AA)
        cv2.putText(img, n, (lx + 30, cy), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img[..., ::-1].copy()


def panels(images: list[np.ndarray], ncol: int = 2, pad: int = 6) -> np.ndarray:
    """Equal-sized charts tiled row by row on white."""
    if not images:
        raise ValueError("panels needs at least one image")
    h, w = images[0].shape[:2]
    nrow = -(-len(images) // ncol)
    ncol = min(ncol, len(images))
    out = np.full((nrow * (h + pad) + pad, ncol * (w + pad) + pad, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, ncol)
        out[pad + r * (h + pad): pad + r * (h + pad) + h, pad + c * (w + pad): pad + c * (w + pad) + w] = im
    return out
