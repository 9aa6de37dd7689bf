"""The evaluation programs as library functions, and their reports.

- `eval_rollout`: the paper's Tables I–II protocol (NWM's) on an NWM-format split: 4 context
  frames, `num_future` frames at the data rate; *rollout* mode predicts autoregressively at
  `fps` frames per second (per-frame deltas summed over each stride, rel_t = stride / 128),
  *time* mode jumps to each horizon (rel_t = frames / 128); LPIPS, PSNR, SSIM (and FID with
  user-supplied Inception weights; DreamSim is reported unavailable) against the true frame at
  each horizon (1, 2, 4, 8, 16 s), per sampler; milliseconds per rollout.
- `eval_plan`: the paper's Table III protocol: CEM (120 samples, 1 iteration, 3 repeats scored by
  the best, 8 steps) towards the frame 8 ahead; ATE, RPE (translation), final position and yaw
  error as NWM computes them (positions in the dataset's spacing units).
- `eval_nav`: image-goal navigation in the built-in world with the chosen actions really
  executed by the simulated robot: open loop (plan once, execute all L steps) and closed loop
  (MPC with a shrinking horizon: execute `replan_every` steps, render what the robot sees,
  replan for the remaining steps); SR (Wilson 95 % interval), NE, collisions, time per plan.

Each writes `<name>.json` (every number), `<name>.md` (tables) and PNG figures to `out_dir`
(written to temporary names, then renamed): rollout strips (truth over prediction per horizon),
CEM candidates with their scores, and trajectory plots / top-down maps of the true, planned and
executed paths. Metrics come from `mwmjax.metrics`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import lpips as L
from mwmjax import metrics as M
from mwmjax import plan as P
from mwmjax.data.loader import stack_samples
from mwmjax.data.samples import PlanningSamples, RolloutSamples
from mwmjax.errors import MWMError
from mwmjax.model import SamplerConfig, WorldModel
from mwmjax.sim.render import render_poses

HORIZONS_S = (1, 2, 4, 8, 16)


# ============================================================================ files
def _atomic_write(path: Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def jsonable(x: Any) -> Any:
    """Numbers, arrays and containers as plain JSON values; non-finite floats become None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (jax.Array, np.ndarray)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    return x


def write_json(path, obj) -> Path:
    return _atomic_write(path, (json.dumps(jsonable(obj), indent=1, allow_nan=False) + "\n").encode())


def write_text(path, text: str) -> Path:
    return _atomic_write(path, text.encode())


def write_png(path, rgb: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise MWMError(f"OpenCV could not encode {path} as PNG")
    return _atomic_write(path, buf.tobytes())


def to_uint8(img) -> np.ndarray:
    """(..., H, W, 3) in [−1, 1] -> uint8 (rounded)."""
    x = (np.clip(np.asarray(img, np.float32), -1.0, 1.0) + 1.0) * 127.5
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def from_uint8(img) -> np.ndarray:
    """uint8 -> float32 in [−1, 1] (the data pipeline's exact values)."""
    from mwmjax.data.transforms import to_unit_range

    return to_unit_range(np.asarray(img, np.uint8))


# ============================================================================ figures (OpenCV)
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
    top = [_label(_tile(context, size), "context")] + [_label(_tile(t, size), f"true {l}") for t, l in zip(truth, labels)]
    bot = [np.full((size, size, 3), 255, np.uint8)] + [_label(_tile(p, size), f"pred {l}") for p, l in zip(pred, labels)]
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
    allp = np.concatenate([np.zeros((1, 2))] + [np.asarray(p, np.float64).reshape(-1, 2) for p in list(paths.values()) + list(extra)])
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


# ============================================================================ helpers
def _summary(v) -> dict:
    a = np.asarray(v, np.float64).reshape(-1)
    if a.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def _select_rows(rows: np.ndarray, max_samples: int | None) -> np.ndarray:
    """At most max_samples rows, evenly spread over the index (deterministic)."""
    if max_samples is None or max_samples >= len(rows):
        return rows
    pick = np.unique(np.linspace(0, len(rows) - 1, max_samples).round().astype(np.int64))
    return rows[pick]


def _batches(ds, builder, rows: np.ndarray, batch_size: int):
    """(batch dict padded to batch_size by repeating its last sample, number of real rows)."""
    for a in range(0, len(rows), batch_size):
        part = [builder.sample(ds, r) for r in rows[a:a + batch_size]]
        n = len(part)
        part += [part[-1]] * (batch_size - n)
        yield stack_samples(part), n


def lpips_fn(lpips_params, lpips_cfg: L.LPIPSConfig):
    """jitted (a, b) -> (B,) LPIPS on [−1, 1] images."""
    f = jax.jit(lambda p, a, b: L.lpips(p, lpips_cfg, a, b))
    return lambda a, b: f(lpips_params, a, b)


def _encode_jit(wm: WorldModel):
    return jax.jit(lambda w, x: w.encode(x))


def _block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def fmt(v):
        if v is None:
            return "—"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# ============================================================================ rollout evaluation
@dataclasses.dataclass(frozen=True)
class RolloutEvalConfig:
    """samplers: e.g. ("ddim25", "ddim5", "ddpm250"); modes: "rollout" and/or "time";
    rollout_fps: frame rates of rollout mode (NWM: 1 and 4); horizons_s: seconds (frames =
    seconds · data fps; horizons beyond num_future are dropped)."""

    samplers: tuple[str, ...] = ("ddim25", "ddim5", "ddpm250")
    modes: tuple[str, ...] = ("rollout", "time")
    rollout_fps: tuple[int, ...] = (1,)
    horizons_s: tuple[float, ...] = HORIZONS_S
    num_future: int = 64
    batch_size: int = 8
    max_samples: int | None = None
    seed: int = 0
    strips: int = 3
    context: str = "latent"

    def __post_init__(self):
        for m in self.modes:
            if m not in ("rollout", "time"):
                raise MWMError(f"rollout eval mode must be 'rollout' or 'time', got {m!r}")
        for s in self.samplers:
            SamplerConfig.parse(s)
        if self.batch_size < 1:
            raise MWMError(f"batch_size must be >= 1, got {self.batch_size}")


def _rollout_runs(cfg: RolloutEvalConfig, fps: float) -> list[dict]:
    """Every (sampler, mode, fps) run with its model-step stride and horizon indices."""
    runs = []
    for sname in cfg.samplers:
        sampler = SamplerConfig.parse(sname)
        for mode in cfg.modes:
            if mode == "time":
                frames = [int(round(h * fps)) for h in cfg.horizons_s]
                keep = [(h, f) for h, f in zip(cfg.horizons_s, frames) if 1 <= f <= cfg.num_future]
                runs.append({"sampler": sampler, "mode": "time", "fps": fps, "stride": None,
                             "horizons": [h for h, _ in keep], "frames": tuple(f for _, f in keep)})
                continue
            for rfps in cfg.rollout_fps:
                stride = fps / rfps
                if stride != int(stride) or stride < 1:
                    raise MWMError(f"rollout at {rfps} fps needs the data rate ({fps} fps) to be a multiple of it")
                stride = int(stride)
                if cfg.num_future % stride:
                    raise MWMError(f"num_future={cfg.num_future} is not a multiple of the {rfps}-fps stride {stride}")
                frames = [int(round(h * fps)) for h in cfg.horizons_s]
                keep = [(h, f) for h, f in zip(cfg.horizons_s, frames) if f % stride == 0 and 1 <= f <= cfg.num_future]
                runs.append({"sampler": sampler, "mode": "rollout", "fps": rfps, "stride": stride,
                             "horizons": [h for h, _ in keep], "frames": tuple(f for _, f in keep)})
    for r in runs:
        if not r["horizons"]:
            raise MWMError(f"no horizon of {cfg.horizons_s} s fits {cfg.num_future} future frames at {fps} fps")
        r["name"] = f"{r['sampler'].name} {r['mode']}" + (f" {r['fps']}fps" if r["mode"] == "rollout" else "")
    return runs


def eval_rollout(wm: WorldModel, ds, cfg: RolloutEvalConfig = RolloutEvalConfig(), *, lpips=None, inception=None,
                 out_dir=None, spec=None, log=print) -> dict:
    """Rollout and time-mode prediction quality per horizon and sampler (see the module doc).

    ds: a TrajectoryDataset at the model's image size; lpips: (params, LPIPSConfig) or None
    (LPIPS reported unavailable); inception: FID Inception params or None (FID unavailable).
    Returns the results dict (also written to out_dir/rollout.{json,md} and PNG strips)."""
    spec = spec or getattr(ds, "spec", None) or wm.spec
    builder = RolloutSamples(spec, context_size=wm.cfg.context_size, num_future=cfg.num_future)
    skipped: list[str] = []
    rows = _select_rows(builder.index(ds, on_bad="skip", skipped=skipped), cfg.max_samples)
    runs = _rollout_runs(cfg, float(spec.fps))
    lp = lpips_fn(*lpips) if lpips is not None else None
    encode = _encode_jit(wm)
    decode = jax.jit(lambda w, z: P.decode_frames(w, z))
    acc = {r["name"]: {"lpips": [[] for _ in r["frames"]], "psnr": [[] for _ in r["frames"]], "ssim": [[] for _ in r["frames"]],
                       "ms": [], "compile_s": None, "pred_u8": [[] for _ in r["frames"]], "true_u8": [[] for _ in r["frames"]],
                       "strips": []} for r in runs}
    key = jax.random.PRNGKey(cfg.seed)
    for bi, (batch, n) in enumerate(_batches(ds, builder, rows, cfg.batch_size)):
        obs = jnp.asarray(batch["obs"])
        ctx = encode(wm, obs)
        deltas = jnp.asarray(batch["deltas"])
        future = batch["future"]
        for run in runs:
            name, s = run["name"], run["sampler"]
            # Common random numbers: every run of a batch starts from the same per-row noise, so
            # samplers and modes are compared on equal draws (rollout at 1 fps and time mode then
            # make the identical first prediction).
            k = jax.random.split(jax.random.fold_in(key, bi), cfg.batch_size)
            if run["mode"] == "time":
                args = (wm, ctx, deltas, k)
                exe, acc[name]["compile_s"] = P.compiled(P.rollout_time_jit, args, horizons=run["frames"], sampler=s)
                idx = list(range(len(run["frames"])))
            else:
                args = (wm, ctx, P.stride_actions(deltas, run["stride"]), jnp.float32(run["stride"] / P.REL_T_SCALE), k)
                exe, acc[name]["compile_s"] = P.compiled(P.rollout_jit, args, sampler=s, context=cfg.context, return_all=True)
                idx = [f // run["stride"] - 1 for f in run["frames"]]
            t0 = time.perf_counter()
            z = _block(exe(*args))
            acc[name]["ms"].append((time.perf_counter() - t0) * 1000.0 / cfg.batch_size)
            pred = np.asarray(decode(wm, z[:, jnp.asarray(idx)]))  # (B, K, H, W, 3), padded rows included
            truth = future[:, [f - 1 for f in run["frames"]]]
            for hi in range(len(run["frames"])):
                # Metrics on the whole padded batch (one compilation), then the real rows kept.
                a, b = jnp.asarray(pred[:, hi]), jnp.asarray(truth[:, hi])
                acc[name]["psnr"][hi] += np.asarray(M.psnr(a, b))[:n].tolist()
                if min(a.shape[1:3]) >= 11:
                    acc[name]["ssim"][hi] += np.asarray(M.ssim(a, b))[:n].tolist()
                if lp is not None:
                    acc[name]["lpips"][hi] += np.asarray(lp(a, b))[:n].tolist()
                if inception is not None:
                    acc[name]["pred_u8"][hi].append(to_uint8(pred[:n, hi]))
                    acc[name]["true_u8"][hi].append(to_uint8(truth[:n, hi]))
            for j in range(n):
                if len(acc[name]["strips"]) < cfg.strips:
                    acc[name]["strips"].append((to_uint8(batch["obs"][j, -1]), to_uint8(truth[j]), to_uint8(pred[j])))
        log(f"rollout eval: batch {bi + 1}/{-(-len(rows) // cfg.batch_size)}")

    results: dict = {"protocol": "rollout", "dataset": spec.name, "num_samples": int(len(rows)), "skipped": skipped,
                     "config": dataclasses.asdict(cfg), "data_fps": float(spec.fps),
                     "lpips_weights": None if lpips is None else getattr(lpips, "source", "given"),
                     "dreamsim": M.dreamsim(), "runs": {}}
    for run in runs:
        a = acc[run["name"]]
        per_h = {}
        for hi, (h, f) in enumerate(zip(run["horizons"], run["frames"])):
            entry = {"frames": f, "psnr": _summary(a["psnr"][hi]), "ssim": _summary(a["ssim"][hi]),
                     "lpips": _summary(a["lpips"][hi]) if lp is not None else {"mean": None, "reason": "no LPIPS weights"}}
            if inception is not None:
                entry["fid"] = M.fid_from_images(np.concatenate(a["pred_u8"][hi]).astype(np.float32) / 127.5 - 1,
                                                 np.concatenate(a["true_u8"][hi]).astype(np.float32) / 127.5 - 1,
                                                 params=inception)
            else:
                entry["fid"] = M.fid_unavailable("no Inception weights: pass --inception-weights PATH (pytorch-fid's "
                                                 f"{M.FID_WEIGHTS_NAME})")
            per_h[f"{h:g}s"] = entry
        steady = a["ms"]  # compiled ahead of time: no call includes compilation
        results["runs"][run["name"]] = {"sampler": run["sampler"].name, "mode": run["mode"], "fps": run["fps"],
                                        "stride": run["stride"], "horizons": per_h,
                                        "ms_per_rollout": float(np.mean(steady)), "compile_s": a["compile_s"]}
    if out_dir is not None:
        out = Path(out_dir)
        for run in runs:
            strips = acc[run["name"]]["strips"]
            if strips:
                labels = [f"{h:g}s" for h in run["horizons"]]
                fig = np.concatenate([rollout_strip(c, t, p, labels) for c, t, p in strips], axis=0)
                results["runs"][run["name"]]["figure"] = str(write_png(out / f"rollout_{_slug(run['name'])}.png", fig).name)
        write_json(out / "rollout.json", results)
        write_text(out / "rollout.md", rollout_markdown(results))
    return results


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s.lower()).strip("_")


def rollout_markdown(results: dict) -> str:
    runs = results["runs"]
    hs = sorted({h for r in runs.values() for h in r["horizons"]}, key=lambda s: float(s[:-1]))
    out = [f"# Rollout evaluation — {results['dataset']}, {results['num_samples']} samples\n"]
    for metric in ("lpips", "psnr", "ssim", "fid"):
        rows = []
        for name, r in runs.items():
            vals = []
            for h in hs:
                e = r["horizons"].get(h, {}).get(metric, {})
                vals.append(e.get("fid") if metric == "fid" else e.get("mean"))
            rows.append([name] + vals)
        out.append(f"\n## {metric.upper()} per horizon\n\n" + markdown_table(["run"] + hs, rows))
    out.append("\n## Time\n\n" + markdown_table(["run", "ms / rollout", "compile s"],
                                                  [[n, r["ms_per_rollout"], r["compile_s"]] for n, r in runs.items()]))
    out.append(f"\nDreamSim: unavailable — {results['dreamsim']['reason']}.\n")
    return "".join(out)


# ============================================================================ planning evaluation
def plan_metrics(pred_positions, pred_yaw, gt_actions, goal_pose) -> dict:
    """NWM's Table III numbers per episode: ATE and RPE (translation, delta 1 frame, identity
    orientations, no alignment) of the planned vs true positions, final position error and
    |wrapped yaw error| to the goal. pred_positions (E, L, 2), pred_yaw (E,), gt_actions (E, L, 3),
    goal_pose (E, 3), xy in spacing units."""
    pp, gt = np.asarray(pred_positions, np.float64), np.asarray(gt_actions, np.float64)
    goal = np.asarray(goal_pose, np.float64)
    e = np.asarray(pred_yaw, np.float64) - goal[:, 2]
    return {"ate": M.ate(gt[..., :2], pp), "rpe_trans": M.rpe(gt[..., :2], pp)[0],
            "final_pos_error": np.linalg.norm(pp[:, -1] - goal[:, :2], axis=-1),
            "final_yaw_error": np.abs(np.arctan2(np.sin(e), np.cos(e)))}


def _time_plan(fn, *args):
    t0 = time.perf_counter()
    r = _block(fn(*args))
    return r, time.perf_counter() - t0


def eval_plan(wm: WorldModel, ds, cem: P.CEMConfig, *, scorer, batch_size: int = 8, max_samples: int | None = None,
              seed: int = 0, figures: int = 3, out_dir=None, spec=None, log=print) -> dict:
    """NWM's planning evaluation (Table III) on an NWM-format split (see the module doc)."""
    spec = spec or getattr(ds, "spec", None) or wm.spec
    builder = PlanningSamples(spec, context_size=wm.cfg.context_size, goal_offset=cem.len_traj, len_traj_pred=cem.len_traj)
    skipped: list[str] = []
    rows = _select_rows(builder.index(ds, on_bad="skip", skipped=skipped), max_samples)
    cem = dataclasses.replace(cem, keep_latents=True)
    scorer = P.as_scorer(scorer)
    encode = _encode_jit(wm)
    decode = jax.jit(lambda w, z: P.decode_frames(w, z))
    per = {k: [] for k in ("ate", "rpe_trans", "final_pos_error", "final_yaw_error", "score", "positions", "yaw")}
    call_s, planner, figs = [], None, []
    key = jax.random.PRNGKey(seed)
    for bi, (batch, n) in enumerate(_batches(ds, builder, rows, batch_size)):
        ctx = encode(wm, jnp.asarray(batch["obs"]))
        goal = jnp.asarray(batch["goal"])
        k = jax.random.fold_in(key, bi)
        if planner is None:
            planner = P.Planner(wm, cem, scorer, ctx, goal)
        r, dt = _time_plan(planner, wm, ctx, goal, k)
        call_s.append(dt)
        m = plan_metrics(r.positions[:n], r.yaw[:n], batch["actions"][:n], batch["goal_pose"][:n])
        for name, v in m.items():
            per[name] += np.asarray(v).tolist()
        per["score"] += np.asarray(r.score[:n]).tolist()
        per["positions"] += np.asarray(r.positions[:n]).tolist()
        per["yaw"] += np.asarray(r.yaw[:n]).tolist()
        for j in range(n):
            if len(figs) < figures:
                figs.append(_plan_figures(wm, decode, r, j, batch, cem, spec))
        log(f"plan eval: batch {bi + 1}/{-(-len(rows) // batch_size)}")
    steady = call_s
    results = {"protocol": "plan", "dataset": spec.name, "num_episodes": int(len(rows)), "skipped": skipped,
               "units": "xy in dataset spacing units (NWM's), yaw in radians", "cem": _cem_dict(cem),
               "metrics": {k: _summary(v) for k, v in per.items() if k not in ("positions", "yaw")}, "per_episode": per,
               "timing": {"compile_s": planner.compile_s, "ms_per_plan_call": 1000 * float(np.mean(steady)),
                          "episodes_per_call": batch_size, "ms_per_episode": 1000 * float(np.mean(steady)) / batch_size}}
    if out_dir is not None:
        out = Path(out_dir)
        results["figures"] = []
        for i, (cand, traj) in enumerate(figs):
            results["figures"].append(write_png(out / f"plan_candidates_{i}.png", cand).name)
            results["figures"].append(write_png(out / f"plan_paths_{i}.png", traj).name)
        write_json(out / "plan.json", results)
        write_text(out / "plan.md", plan_markdown(results))
    return results


def _cem_dict(cem: P.CEMConfig) -> dict:
    d = dataclasses.asdict(cem)
    d["sampler"] = cem.sampler.name
    return d


def _plan_figures(wm, decode, r: P.CEMResult, j: int, batch: dict, cem: P.CEMConfig, spec, show: int = 11):
    """(candidates figure, start-frame path plot) for episode j of a CEM result."""
    scores = np.asarray(r.scores[j])
    order = np.argsort(-scores)[:show]
    lat = r.latents[j]  # (R, S, h, w, c)
    # The repeat that scored best for each shown candidate is the frame it was judged by (for "best").
    imgs = np.asarray(decode(wm, lat[0, jnp.asarray(order)]))
    cand = candidates_figure(to_uint8(batch["goal"][j]), to_uint8(imgs), scores[order].tolist(), ranks=list(range(len(order))))
    amin, amax = tuple(spec.action_min), tuple(spec.action_max)
    d = P.plan_deltas(r.samples[j], cem.len_traj, None, amin, amax)
    pos, _ = P.plan_path(d, None, amin, amax)
    elite = np.asarray(pos)[np.asarray(r.elite[j])]
    traj = trajectory_plot({"true": batch["actions"][j][:, :2], "plan": np.asarray(r.positions[j])},
                           {"true": GREEN, "plan": RED}, extra=list(elite), title="grey: elite candidates")
    return cand, traj


def plan_markdown(results: dict) -> str:
    m = results["metrics"]
    rows = [[k, v["mean"], v["std"], v["n"]] for k, v in m.items()]
    c = results["cem"]
    t = results["timing"]
    return (f"# Planning evaluation — {results['dataset']}, {results['num_episodes']} episodes\n\n"
            f"CEM: {c['num_samples']} samples, top-{c['topk']}, {c['iterations']} iteration(s), {c['repeats']} repeat(s) "
            f"({c['aggregate']}), {c['len_traj']} steps, {c['sampler']}, refit {c['refit']}. Units: {results['units']}.\n\n"
            + markdown_table(["metric", "mean", "std", "n"], rows)
            + f"\nTime: compile {t['compile_s']:.2f} s, {t['ms_per_plan_call']:.1f} ms per plan call of "
              f"{t['episodes_per_call']} episodes ({t['ms_per_episode']:.1f} ms per episode).\n")


# ============================================================================ built-in world navigation
@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Image-goal navigation episodes in the built-in world.

    Episodes are cut from the scripted operator's drives (mwmjax.sim.synth): the context is the
    true frames at the last `context` poses, the goal is the frame `goal_offset` steps ahead
    (at least `min_goal_distance` m away, no collision on the way). success_radius: metres.
    closed loop replans every `replan_every` executed steps for the remaining steps."""

    episodes: int = 16
    modes: tuple[str, ...] = ("open", "closed")
    replan_every: int = 2
    success_radius: float = 0.5
    min_goal_distance: float = 1.0
    seed: int = 0
    fov_deg: float = 90.0
    figures: int = 3
    traj_len: int = 48

    def __post_init__(self):
        for m in self.modes:
            if m not in ("open", "closed"):
                raise MWMError(f"nav mode must be 'open' or 'closed', got {m!r}")
        if self.episodes < 1 or self.replan_every < 1:
            raise MWMError("nav needs episodes >= 1 and replan_every >= 1")


def nav_episodes(world, nav: NavConfig, context_size: int, goal_offset: int) -> dict:
    """Episodes from operator drives: ctx_poses (E, ctx, 3), start (E, 3), goal (E, 3),
    true_path (E, goal_offset + 1, 3), world poses."""
    from mwmjax.sim.synth import simulate_poses

    need = context_size - 1 + goal_offset + 1
    if nav.traj_len < need:
        raise MWMError(f"NavConfig.traj_len={nav.traj_len} is shorter than the {need} frames an episode needs")
    rng = np.random.default_rng(nav.seed)
    eps: list[tuple[np.ndarray, int]] = []
    for round_ in range(8):
        poses, hit = simulate_poses(world, nav.seed * 1000 + round_, max(2 * nav.episodes, 4), nav.traj_len)
        for i in range(len(poses)):
            ts = np.arange(context_size - 1, nav.traj_len - goal_offset)
            for t in np.roll(ts, -int(rng.integers(len(ts)))):
                a, b = t - context_size + 1, t + goal_offset
                if hit[i, a:b].any():
                    continue
                if np.linalg.norm(poses[i, b, :2] - poses[i, t, :2]) < nav.min_goal_distance:
                    continue
                eps.append((poses[i], int(t)))
                break
            if len(eps) == nav.episodes:
                break
        if len(eps) == nav.episodes:
            break
    if len(eps) < nav.episodes:
        raise MWMError(f"found only {len(eps)} of {nav.episodes} navigation episodes with a goal >= "
                       f"{nav.min_goal_distance} m away; lower --min-goal-distance or the episode count")
    ctx = np.stack([p[t - context_size + 1:t + 1] for p, t in eps])
    true = np.stack([p[t:t + goal_offset + 1] for p, t in eps])
    return {"ctx_poses": ctx, "start": true[:, 0], "goal": true[:, -1], "true_path": true}


def execute(world, start: np.ndarray, waypoints: np.ndarray, steps: int):
    """Drive each robot from start (E, 3) towards its world-frame waypoints (E, ≥steps, 3), one
    `robot.step` per waypoint. -> (poses (E, steps + 1, 3), collided (E, steps))."""
    from mwmjax.sim.robot import step_batch

    poses, hits = [np.asarray(start, np.float32)], []
    for j in range(steps):
        a = P.action_to(jnp.asarray(poses[-1]), jnp.asarray(waypoints[:, j]))
        q, h = step_batch(world, jnp.asarray(poses[-1]), a)
        poses.append(np.asarray(q))
        hits.append(np.asarray(h))
    return np.stack(poses, 1), np.stack(hits, 1) if hits else np.zeros((len(start), 0), bool)


def eval_nav(wm: WorldModel, world, cem: P.CEMConfig, nav: NavConfig = NavConfig(), *, scorer, out_dir=None,
             log=print) -> dict:
    """Open- and closed-loop image-goal navigation in the built-in world (see the module doc)."""
    spec = wm.spec
    hw = P.model_image_hw(wm)
    L_ = cem.len_traj
    ep = nav_episodes(world, nav, wm.cfg.context_size, L_)
    e = len(ep["start"])
    scorer = P.as_scorer(scorer)
    cem = dataclasses.replace(cem, keep_latents=nav.figures > 0)
    encode = _encode_jit(wm)
    decode = jax.jit(lambda w, z: P.decode_frames(w, z))
    goal_img = jnp.asarray(from_uint8(render_poses(world, ep["goal"], hw, nav.fov_deg, chunk=64)))
    ctx_img = from_uint8(render_poses(world, ep["ctx_poses"], hw, nav.fov_deg, chunk=64))
    key = jax.random.PRNGKey(nav.seed)
    planner = P.Planner(wm, cem, scorer, encode(wm, jnp.asarray(ctx_img)), goal_img)
    compile_s = planner.compile_s
    results: dict = {"protocol": "nav", "episodes": e, "goals": ep["goal"], "starts": ep["start"], "nav": dataclasses.asdict(nav), "cem": _cem_dict(cem),
                     "units": "metres, radians", "compile_s": compile_s,
                     "start_distance": _summary(np.linalg.norm(ep["goal"][:, :2] - ep["start"][:, :2], axis=-1)),
                     "modes": {}}
    figs: dict = {}
    for mode in nav.modes:
        every = L_ if mode == "open" else nav.replan_every
        frames = list(np.swapaxes(ctx_img, 0, 1))
        pose = ep["start"].astype(np.float32)
        executed, collided, planned, plan_s, first = [pose], [], [], [], None
        done, plans = 0, 0
        while done < L_:
            n = L_ - done
            ctx = encode(wm, jnp.asarray(np.stack(frames[-wm.cfg.context_size:], 1)))
            k = jax.random.fold_in(key, 1000 * (mode == "closed") + plans)
            r, dt = _time_plan(lambda: planner(wm, ctx, goal_img, k, n_steps=jnp.full((e,), n)))
            plan_s.append(dt)
            first = r if first is None else first
            local = P.plan_poses(r.positions, r.deltas, spec.metric_waypoint_spacing)
            wps = np.asarray(P.to_world(jnp.asarray(pose), local))
            planned.append(wps[:, :n])
            steps = min(every, n)
            poses, hits = execute(world, pose, wps, steps)
            executed += list(np.swapaxes(poses[:, 1:], 0, 1))
            collided.append(hits)
            pose = poses[:, -1]
            done += steps
            plans += 1
            if done < L_:
                new = render_poses(world, poses[:, 1:], hw, nav.fov_deg, chunk=64)
                frames += list(np.swapaxes(from_uint8(new), 0, 1))
        path = np.stack(executed, 1)
        hits = np.concatenate(collided, 1)
        ne = M.navigation_error(path[:, -1, :2], ep["goal"][:, :2])
        succ = int(np.sum(ne <= nav.success_radius))
        lo, hi = M.wilson_interval(succ, e)
        steady = plan_s
        results["modes"][mode] = {
            "success_rate": succ / e, "success_ci95": [lo, hi], "successes": succ,
            "navigation_error": _summary(ne), "ne_per_episode": ne, "final_poses": path[:, -1],
            "collisions": hits.sum(1),
            "collisions_per_episode": _summary(hits.sum(1)), "episodes_with_collision": float(np.mean(hits.any(1))),
            "plans_per_episode": plans, "ms_per_plan_call": 1000 * float(np.mean(steady)),
            "ms_per_episode_plan": 1000 * float(np.mean(steady)) / e,
            "final_yaw_error": _summary(np.abs(np.arctan2(np.sin(path[:, -1, 2] - ep["goal"][:, 2]),
                                                          np.cos(path[:, -1, 2] - ep["goal"][:, 2])))),
        }
        figs[mode] = (path, planned, first)
        log(f"nav eval ({mode} loop): SR {succ}/{e}, NE {float(np.mean(ne)):.3f} m")
    if out_dir is not None:
        out = Path(out_dir)
        names = []
        colors = {"true": GREEN, "open: planned": (120, 160, 255), "open: executed": BLUE,
                  "closed: planned": (255, 170, 120), "closed: executed": RED}
        for j in range(min(nav.figures, e)):
            paths = {"true": ep["true_path"][j]}
            for mode, (path, planned, _) in figs.items():
                paths[f"{mode}: planned"] = np.concatenate([ep["start"][j:j + 1]] + [p[j] for p in planned[:1]])
                paths[f"{mode}: executed"] = path[j]
            pts = np.concatenate([p[:, :2] for p in paths.values()])
            img = topdown_map(world, paths, colors, goal_xy=ep["goal"][j], crop_to=pts)
            names.append(write_png(out / f"nav_map_{j}.png", img).name)
            mode0 = next(iter(figs))
            first = figs[mode0][2]
            if first is not None and first.latents is not None:
                scores = np.asarray(first.scores[j])
                order = np.argsort(-scores)[:11]
                imgs = np.asarray(decode(wm, first.latents[j, 0, jnp.asarray(order)]))
                cand = candidates_figure(to_uint8(goal_img[j]), to_uint8(imgs), scores[order].tolist())
                names.append(write_png(out / f"nav_candidates_{j}.png", cand).name)
        results["figures"] = names
        write_json(out / "nav.json", results)
        write_text(out / "nav.md", nav_markdown(results))
    return results


def nav_markdown(results: dict) -> str:
    rows = []
    for mode, m in results["modes"].items():
        lo, hi = m["success_ci95"]
        rows.append([f"{mode} loop", m["success_rate"], f"[{lo:.2f}, {hi:.2f}]", m["navigation_error"]["mean"],
                     m["collisions_per_episode"]["mean"], m["plans_per_episode"], m["ms_per_plan_call"],
                     m["ms_per_episode_plan"]])
    n = results["nav"]
    return (f"# Navigation in the built-in world — {results['episodes']} episodes\n\n"
            f"Goal {results['cem']['len_traj']} steps ahead on an operator's path (start distance "
            f"{results['start_distance']['mean']:.2f} m on average); success within {n['success_radius']} m; "
            f"closed loop replans every {n['replan_every']} steps. CEM compile {results['compile_s']:.2f} s.\n\n"
            + markdown_table(["mode", "SR", "SR 95% CI", "NE (m)", "collisions / ep", "plans / ep",
                              "ms / plan call", "ms / episode plan"], rows))
