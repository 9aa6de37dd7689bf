"""Rollout quality, the paper's Tables I–II protocol (NWM's): per sampler and mode, LPIPS, PSNR,
SSIM (and FID with user-supplied Inception weights) against the true frame at each horizon, and
milliseconds per rollout. Writes rollout.json, rollout.md, a PNG of strips per run (truth, model
and copy-last-frame rows with each tile's LPIPS) and, with `video`, an MP4 per strip of a
rollout-mode run (truth | model | copy last frame at every step, with the LPIPS of each).

Two model-free baselines are scored on the same samples and horizons: "copy last frame" (the
newest context frame, i.e. predicting no motion) and "mean frame" (one constant image, the
pixel mean of the evaluated data). A model that does not beat them has learnt nothing about
the actions. Every metric keeps its per-sample values (`values`), so two runs are compared by
their paired differences (`paired`, mwmjax.stats). PSNR is capped at the 8-bit floor
(metrics.PSNR_CAP_DB), so a copied frame of a robot standing still stays finite."""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import distributed, stats
from mwmjax import metrics as M
from mwmjax.compilation import compiled
from mwmjax.data.actions import step_actions
from mwmjax.data.samples import RolloutSamples
from mwmjax.data.transforms import to_uint8
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.evaluate import common
from mwmjax.evaluate.common import block, encode_jit, lpips_fn, markdown_table, select_rows, slug, summary
from mwmjax.evaluate.figures import PAD, rollout_strip, rollout_video_frames, stack, titled, write_mp4, write_png
from mwmjax.files import write_json, write_text
from mwmjax.inception import FID_WEIGHTS_NAME, fid_from_images, fid_unavailable
from mwmjax.model import WorldModel
from mwmjax.planning.rollout import (
    REL_T_SCALE,
    decode_frames,
    rollout,
    rollout_jit,
    rollout_time,
    rollout_time_jit,
    stride_actions,
)

HORIZONS_S = (1, 2, 4, 8, 16)
BASELINES = ("copy last frame", "mean frame")
ROLLOUT_ACTIONS = ("nwm", "relative")


@dataclasses.dataclass(frozen=True)
class RolloutEvalConfig:
    """samplers: the `SamplerConfig`s compared (default DDIM 25, DDIM 5, DDPM 250); modes: "rollout" and/or "time";
    rollout_fps: frame rates of rollout mode (NWM: 1 and 4); horizons_s: seconds (frames =
    seconds · data fps; horizons beyond num_future are dropped); strips: samples drawn per run
    (the first ones); video: also an MP4 of each strip's rollout, every step of rollout mode."""

    samplers: tuple[SamplerConfig, ...] = (SamplerConfig("ddim", 25), SamplerConfig("ddim", 5), SamplerConfig("ddpm", 250))
    modes: tuple[str, ...] = ("rollout", "time")
    rollout_fps: tuple[int, ...] = (1,)
    horizons_s: tuple[float, ...] = HORIZONS_S
    num_future: int = 64
    batch_size: int = 8
    max_samples: int | None = None
    seed: int = 0
    strips: int = 3
    context: str = "latent"
    actions: str = "nwm"  # rollout actions: "nwm" (per-frame deltas summed per stride, NWM's eval) | "relative"
    baselines: bool = True  # also score BASELINES on the same samples
    mean_frames: int = 512  # frames of the evaluated data the mean frame averages
    video: bool = False

    def __post_init__(self):
        for m in self.modes:
            if m not in ("rollout", "time"):
                raise MWMError(f"rollout eval mode must be 'rollout' or 'time', got {m!r}")
        for s in self.samplers:
            if not isinstance(s, SamplerConfig):
                raise MWMError(f"rollout eval samplers must be SamplerConfig values (SamplerConfig.parse reads "
                               f"'ddim5'), got {s!r}")
        if self.batch_size < 1:
            raise MWMError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.actions not in ROLLOUT_ACTIONS:
            raise MWMError(f"rollout actions must be one of {ROLLOUT_ACTIONS}, got {self.actions!r}")
        if self.video and ("rollout" not in self.modes or self.strips < 1):
            raise MWMError("a rollout video shows every step of a rollout-mode run for the samples drawn as strips: "
                           f"it needs 'rollout' among the modes (got {self.modes}) and strips >= 1 (got {self.strips})")


def _rollout_runs(cfg: RolloutEvalConfig, fps: float) -> list[dict]:
    """Every (sampler, mode, fps) run with its model-step stride and horizon indices."""
    runs = []
    for sampler in cfg.samplers:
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


def mean_frame(ds, n: int) -> np.ndarray:
    """The pixel mean (H, W, 3) of up to n frames spread evenly over every trajectory of ds."""
    lens = np.array([ds.traj_len(i) for i in range(ds.num_trajectories)])
    flat = np.unique(np.linspace(0, lens.sum() - 1, min(n, int(lens.sum()))).round().astype(np.int64))
    traj = np.searchsorted(np.cumsum(lens), flat, side="right")
    t = flat - np.concatenate([[0], np.cumsum(lens)[:-1]])[traj]
    frames = [ds.frames(int(i), np.array([int(f)]))[0] for i, f in zip(traj, t)]
    return np.mean(frames, axis=0, dtype=np.float64).astype(np.float32)


def paired(results: dict, a: str, b: str, metric: str, horizon: str, **kw) -> dict:
    """The paired difference a − b of two runs (or baselines) of `results` in `metric` at
    `horizon` ("4s"): stats.paired_ci of their per-sample values."""
    va = results["runs"][a]["horizons"][horizon][metric]["values"]
    vb = results["runs"][b]["horizons"][horizon][metric]["values"]
    return stats.paired_ci(va, vb, **kw)


def _score(acc: dict, hi: int, pred, truth, n: int, lp) -> None:
    """Append the real rows' PSNR, SSIM and LPIPS of pred vs truth (B, H, W, 3) at horizon index hi."""
    # Metrics on the whole padded batch (one compilation), then the real rows kept.
    a, b = jnp.asarray(pred), jnp.asarray(truth)
    acc["psnr"][hi] += np.asarray(M.psnr(a, b, max_db=M.PSNR_CAP_DB))[:n].tolist()
    if min(a.shape[1:3]) >= 11:
        acc["ssim"][hi] += np.asarray(M.ssim(a, b))[:n].tolist()
    if lp is not None:
        acc["lpips"][hi] += np.asarray(lp(a, b))[:n].tolist()


def _setup(wm: WorldModel, ds, cfg: RolloutEvalConfig, spec, lpips):
    """What both evaluations start from: the dataset spec, the sample builder, the skipped-data
    messages it fills, the selected sample rows, the runs, the LPIPS function (or None) and the
    compiled encoder and decoder of `wm`."""
    spec = spec or getattr(ds, "spec", None) or wm.spec
    builder = RolloutSamples(spec, context_size=wm.cfg.context_size, num_future=cfg.num_future)
    skipped: list[str] = []
    rows = select_rows(builder.index(ds, on_bad="skip", skipped=skipped), cfg.max_samples)
    lp = lpips_fn(*lpips) if lpips is not None else None
    decode = jax.jit(lambda w, z: decode_frames(w, z))
    return spec, builder, skipped, rows, _rollout_runs(cfg, float(spec.fps)), lp, encode_jit(wm), decode


@functools.partial(jax.jit, static_argnames=("sampler", "context"))
def _rollout_models(params, wm: WorldModel, ctx, actions, rel_t, keys, sampler: SamplerConfig, context: str):
    """rollout of every model of a stacked params tree (K, ...) in one call -> (K, B, T, h, w, c)."""
    return jax.vmap(lambda p: rollout(wm.replace(params=p), ctx, actions, rel_t, keys, sampler, context=context))(params)


@functools.partial(jax.jit, static_argnames=("horizons", "sampler"))
def _rollout_time_models(params, wm: WorldModel, ctx, deltas, keys, horizons: tuple[int, ...], sampler: SamplerConfig):
    """rollout_time of every model of a stacked params tree -> (K, B, len(horizons), h, w, c)."""
    return jax.vmap(lambda p: rollout_time(wm.replace(params=p), ctx, deltas, horizons, keys, sampler))(params)


def _accumulator(run: dict, stash: bool) -> dict:
    """A run's per-horizon metric lists, timings, strips and videos (and, with `stash`, the uint8
    frames FID needs)."""
    per = lambda: [[] for _ in run["frames"]]  # noqa: E731
    return {"lpips": per(), "psnr": per(), "ssim": per(), "ms": [], "compile_s": None,
            "pred_u8": per() if stash else None, "true_u8": per() if stash else None, "strips": [], "videos": []}


def _call(run: dict, wm: WorldModel, stacked, ctx, deltas, batch, spec, keys, cfg: RolloutEvalConfig):
    """-> (the compiled rollout of `run`, its arguments, its compile seconds, the step index of each
    scored horizon). stacked: None (one model, `wm`) or the stacked parameters of K models, whose
    call returns a leading K axis."""
    s = run["sampler"]
    if run["mode"] == "time":
        if stacked is None:
            args = (wm, ctx, deltas, keys)
            exe, compile_s = compiled(rollout_time_jit, args, horizons=run["frames"], sampler=s)
        else:
            args = (stacked, wm, ctx, deltas, keys)
            exe, compile_s = compiled(_rollout_time_models, args, horizons=run["frames"], sampler=s)
        return exe, args, compile_s, list(range(len(run["frames"])))
    acts = (stride_actions(deltas, run["stride"]) if cfg.actions == "nwm" else jnp.asarray(
        step_actions(batch["poses"][:, ::run["stride"]], spec.metric_waypoint_spacing, spec.action_min,
                     spec.action_max), jnp.float32))
    rel_t = jnp.float32(run["stride"] / REL_T_SCALE)
    if stacked is None:
        args = (wm, ctx, acts, rel_t, keys)
        exe, compile_s = compiled(rollout_jit, args, sampler=s, context=cfg.context, return_all=True)
    else:
        args = (stacked, wm, ctx, acts, rel_t, keys)
        exe, compile_s = compiled(_rollout_models, args, sampler=s, context=cfg.context)
    return exe, args, compile_s, [f // run["stride"] - 1 for f in run["frames"]]


def eval_rollout(wm, ds, cfg: RolloutEvalConfig = RolloutEvalConfig(), *, lpips=None, inception=None,
                 out_dir=None, spec=None, model_name: str = "model", names=None, log=print):
    """Rollout and time-mode prediction quality per horizon and sampler (see the module doc), of
    one world model or of K at once.

    wm: a WorldModel, or a sequence of K world models of one architecture and tokenizer (a
    sweep's runs, a demo's ablations): their stacked parameters (`model.stack_models`) go through
    each sampler and mode as one compiled, vmapped call per batch. Every model sees the same
    samples and per-row noise, so result k equals the evaluation of wm[k] alone to float
    tolerance, and any two are compared by their paired per-sample differences (`paired`).
    ds: a TrajectoryDataset at the model's image size; lpips: (params, LPIPSConfig) or None
    (LPIPS reported unavailable); inception: FID Inception params or None (FID unavailable);
    model_name (one model) / names (K models; default "model 0", "model 1", ...): what the
    results and figures call each model.

    Returns the results dict, or one per model for a sequence (the baselines scored once and
    shared; ms_per_rollout is the batch time over K × batch rows), written with out_dir to
    out_dir/rollout.{json,md} (one model) or out_dir/<slug(name)>/rollout.{json,md}, with PNG
    strips and, with cfg.video, MP4s beside."""
    many = not isinstance(wm, WorldModel)
    wms = list(wm) if many else [wm]
    names = [model_name] if not many else (list(names) if names is not None else [f"model {i}" for i in range(len(wms))])
    if len(names) != len(wms):
        raise MWMError(f"eval_rollout: {len(names)} names for {len(wms)} models")
    if many:
        from mwmjax.model import stack_models

        stacked = stack_models(wms).params
    else:
        stacked = None
    base = wms[0]
    spec, builder, skipped, rows, runs, lp, encode, decode = _setup(base, ds, cfg, spec, lpips)
    accs = tuple({r["name"]: _accumulator(r, inception is not None) for r in runs} for _ in wms)
    # the baselines at every horizon any run scores, as (horizon, frame) pairs
    base_h = sorted({(h, f) for r in runs for h, f in zip(r["horizons"], r["frames"])}, key=lambda x: x[1])
    base_acc = {b: {m: [[] for _ in base_h] for m in ("lpips", "psnr", "ssim")} for b in (BASELINES if cfg.baselines else ())}
    mean_img = mean_frame(ds, cfg.mean_frames) if cfg.baselines else None
    key = jax.random.PRNGKey(cfg.seed)
    for bi, batch, n in common.process_batches(ds, builder, rows, cfg.batch_size):  # this process's share
        ctx = encode(base, jnp.asarray(batch["obs"]))
        deltas = jnp.asarray(batch["deltas"])
        future = batch["future"]
        for run in runs:
            name = run["name"]
            # Common random numbers: every run and model of a batch starts from the same per-row
            # noise, so samplers, modes and models are compared on equal draws (rollout at 1 fps
            # and time mode then make the identical first prediction).
            k = jax.random.split(jax.random.fold_in(key, bi), cfg.batch_size)
            exe, args, compile_s, idx = _call(run, base, stacked, ctx, deltas, batch, spec, k, cfg)
            t0 = time.perf_counter()
            z = block(exe(*args))  # (B, T, h, w, c), or (K, B, T, h, w, c)
            ms = (time.perf_counter() - t0) * 1000.0 / (cfg.batch_size * len(wms))
            pred = np.asarray(decode(base, jnp.take(z, jnp.asarray(idx), axis=-4)))  # (..., B, horizons, H, W, 3)
            truth = future[:, [f - 1 for f in run["frames"]]]
            for m, a in enumerate(accs):
                a, p = a[name], (pred[m] if many else pred)
                a["ms"].append(ms)
                a["compile_s"] = compile_s
                for hi in range(len(run["frames"])):
                    _score(a, hi, p[:, hi], truth[:, hi], n, lp)
                    if inception is not None:
                        a["pred_u8"][hi].append(to_uint8(p[:n, hi]))
                        a["true_u8"][hi].append(to_uint8(truth[:n, hi]))
                want = min(cfg.strips - len(a["strips"]), n)  # the first rows of the evaluation are drawn
                for j in range(want):
                    a["strips"].append((to_uint8(batch["obs"][j]), to_uint8(truth[j]), to_uint8(p[j])))
                if cfg.video and run["mode"] == "rollout" and want > 0:
                    a["videos"] += _video_steps(base, decode, z[m] if many else z, batch, run["stride"], want, lp)
        for bname, bacc in base_acc.items():
            const = batch["obs"][:, -1] if bname == "copy last frame" else np.broadcast_to(mean_img, batch["obs"][:, -1].shape)
            for hi, (_, f) in enumerate(base_h):
                _score(bacc, hi, const, future[:, f - 1], n, lp)
        log(f"{distributed.tag()}rollout eval{f' ({len(wms)} models)' if many else ''}: "
            f"batch {bi + 1}/{-(-len(rows) // cfg.batch_size)}")
    accs, base_acc = common.gather_parts((accs, base_acc))
    baselines = {bname: {"sampler": None, "mode": "baseline", "fps": None, "stride": None,
                         "horizons": {f"{h:g}s": _entry(f, bacc, hi, lp is not None) for hi, (h, f) in enumerate(base_h)},
                         "ms_per_rollout": None, "compile_s": None} for bname, bacc in base_acc.items()}
    out = []
    for model_name, acc in zip(names, accs):
        results = _results(acc, runs, baselines, cfg, spec, rows, skipped, lpips, lp, inception, model_name)
        if out_dir is not None and distributed.is_writer():
            _write(Path(out_dir) / slug(model_name) if many else Path(out_dir), results, acc, runs, spec, len(rows))
        out.append(results)
    return out if many else out[0]


def _results(acc: dict, runs, baselines: dict, cfg: RolloutEvalConfig, spec, rows, skipped, lpips, lp, inception,
             model_name: str) -> dict:
    """One model's results dict from its gathered accumulators (FID computed here, from the stash)."""
    results: dict = {"protocol": "rollout", "model": model_name, "dataset": spec.name, "num_samples": int(len(rows)),
                     "skipped": skipped,
                     "config": dataclasses.asdict(cfg), "data_fps": float(spec.fps),
                     "lpips_weights": None if lpips is None else getattr(lpips, "source", "given"),
                     "dreamsim": M.dreamsim(), "runs": {}}
    for run in runs:
        a = acc[run["name"]]
        a["strips"] = a["strips"][:cfg.strips]
        per_h = {}
        for hi, (h, f) in enumerate(zip(run["horizons"], run["frames"])):
            entry = _entry(f, a, hi, lp is not None)
            if inception is not None:
                entry["fid"] = fid_from_images(np.concatenate(a["pred_u8"][hi]).astype(np.float32) / 127.5 - 1,
                                               np.concatenate(a["true_u8"][hi]).astype(np.float32) / 127.5 - 1,
                                               params=inception)
            else:
                entry["fid"] = fid_unavailable("no Inception weights: pass --inception-weights PATH (pytorch-fid's "
                                               f"{FID_WEIGHTS_NAME})")
            per_h[f"{h:g}s"] = entry
        steady = stats.mean_ci(a["ms"])  # one timed call per batch, compiled ahead of time: none includes compilation
        results["runs"][run["name"]] = {"sampler": run["sampler"].name, "mode": run["mode"], "fps": run["fps"],
                                        "stride": run["stride"], "horizons": per_h,
                                        "ms_per_rollout": steady["mean"], "ms_per_rollout_ci95": steady["ci95"],
                                        "ms_per_rollout_calls": [float(t) for t in a["ms"]], "compile_s": a["compile_s"]}
    results["runs"].update(baselines)
    return results


def _write(out: Path, results: dict, acc: dict, runs, spec, num_samples: int) -> None:
    """rollout.json, rollout.md, each run's PNG of strips and its videos into `out` (the figures'
    file names are recorded in `results`)."""
    model_name = results["model"]
    for run in runs:
        name = run["name"]
        copy = results["runs"].get("copy last frame", {}).get("horizons", {})
        lp_copy = [copy[f"{h:g}s"]["lpips"].get("values") if copy else None for h in run["horizons"]]
        lp_model = [results["runs"][name]["horizons"][f"{h:g}s"]["lpips"].get("values") for h in run["horizons"]]
        fig = _strips_figure(acc[name]["strips"], run, lp_model, lp_copy, spec, model_name, num_samples)
        if fig is not None:
            results["runs"][name]["figure"] = write_png(out / f"rollout_{slug(name)}.png", fig).name
        for i, v in enumerate(acc[name]["videos"]):
            # at the scored horizons the video shows the reported numbers themselves
            for hi, f in enumerate(run["frames"]):
                for key, vals in (("lpips_model", lp_model[hi]), ("lpips_copy", lp_copy[hi])):
                    if v[key] is not None and vals is not None:
                        v[key][f // run["stride"] - 1] = vals[i]
            frames = rollout_video_frames(
                v["context"], v["truth"], v["pred"], v["lpips_model"], v["lpips_copy"], step_s=1.0 / run["fps"],
                title=[f"{model_name} | {name} | {len(v['truth']) / run['fps']:g} s",
                       f"sample {i + 1} of {num_samples} ({spec.name}): truth | model | copy last frame"])
            file = write_mp4(out / f"rollout_{slug(name)}_{i}.mp4", frames, fps=run["fps"]).name
            results["runs"][name].setdefault("videos", []).append(
                {"file": file, "frames": len(frames), "fps": run["fps"], "lpips_model": v["lpips_model"],
                 "lpips_copy": v["lpips_copy"]})
    write_json(out / "rollout.json", results)
    write_text(out / "rollout.md", rollout_markdown(results))


def _video_steps(wm, decode, z, batch, stride: int, rows: int, lp) -> list[dict]:
    """Every step of the first `rows` rollouts of a batch for their videos: context (C, H, W, 3),
    truth and pred (T, H, W, 3) uint8, and the LPIPS of model and copy-last-frame to the true
    frame at each step (T,) (None without LPIPS), from the metric the evaluation scores with, on
    whole padded batches as it does."""
    pred = np.asarray(decode(wm, z))  # (B, T, H, W, 3): every step
    truth = batch["future"][:, stride - 1::stride][:, :pred.shape[1]]
    last = jnp.asarray(batch["obs"][:, -1])
    per = {"lpips_model": None, "lpips_copy": None}
    if lp is not None:
        per = {"lpips_model": np.stack([np.asarray(lp(jnp.asarray(pred[:, t]), jnp.asarray(truth[:, t])))
                                        for t in range(pred.shape[1])], 1),
               "lpips_copy": np.stack([np.asarray(lp(last, jnp.asarray(truth[:, t]))) for t in range(pred.shape[1])], 1)}
    return [{"context": to_uint8(batch["obs"][j]), "truth": to_uint8(truth[j]), "pred": to_uint8(pred[j]),
             **{k: None if v is None else [float(x) for x in v[j]] for k, v in per.items()}} for j in range(rows)]


def _strips_figure(strips, run: dict, lp_model, lp_copy, spec, model_name: str, num_samples: int):
    """The PNG of a run's strips under a title, or None without strips. lp_model, lp_copy: per
    horizon, the per-sample LPIPS values (None where not computed)."""
    if not strips:
        return None
    c = len(strips[0][0])
    times = [-(c - 1 - i) * spec.context_spacing / spec.fps for i in range(c)]
    labels = [f"{h:g}s" for h in run["horizons"]]
    pick = lambda vals, s: None if any(v is None for v in vals) else [v[s] for v in vals]  # noqa: E731
    parts = [rollout_strip(ctx, t, p, labels, context_times=times, lpips_model=pick(lp_model, s),
                           lpips_copy=pick(lp_copy, s), name=f"sample {s + 1}") for s, (ctx, t, p) in enumerate(strips)]
    return titled(stack(parts, gap=3 * PAD),
                  f"{model_name} | {run['name']} | horizons {', '.join(f'{h:g}' for h in run['horizons'])} s",
                  f"the first {len(strips)} of {num_samples} samples ({spec.name}); rows: truth (every context frame, "
                  "then the true frame), model, copy last frame; under each tile its LPIPS to the true frame "
                  "(lower is better)")


def _entry(frames: int, acc: dict, hi: int, has_lpips: bool) -> dict:
    """One horizon's summaries, each with its per-sample values (for paired comparisons)."""
    def s(metric):
        return {**summary(acc[metric][hi]), "values": [float(v) for v in acc[metric][hi]]}
    return {"frames": frames, "psnr": s("psnr"), "ssim": s("ssim"),
            "lpips": s("lpips") if has_lpips else {"mean": None, "reason": "no LPIPS weights"}}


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
    base = "copy last frame"
    if base in runs and runs[base]["horizons"]:
        rows = []
        for name, r in runs.items():
            if r["mode"] == "baseline":
                continue
            for metric in ("lpips", "psnr"):
                cells = []
                for h in hs:
                    if (h not in r["horizons"] or h not in runs[base]["horizons"]
                            or len(r["horizons"][h][metric].get("values") or ()) < 2):
                        cells.append(None)
                        continue
                    d = paired(results, name, base, metric, h)
                    cells.append(f"{d['diff']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]")
                rows.append([name, metric.upper()] + cells)
        out.append(f"\n## Paired difference to \"{base}\" (run − baseline, mean and 95 % t-interval; "
                   "LPIPS: lower is better, PSNR: higher is better)\n\n" + markdown_table(["run", "metric"] + hs, rows))
    out.append("\n## Time\n\n" + markdown_table(["run", "ms / rollout", "compile s"],
                                                  [[n, r["ms_per_rollout"], r["compile_s"]] for n, r in runs.items()]))
    out.append(f"\nDreamSim: unavailable — {results['dreamsim']['reason']}.\n")
    return "".join(out)
