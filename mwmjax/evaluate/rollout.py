"""Rollout quality, the paper's Tables I–II protocol (NWM's): per sampler and mode, LPIPS, PSNR,
SSIM (and FID with user-supplied Inception weights) against the true frame at each horizon, and
milliseconds per rollout. Writes rollout.json, rollout.md and strips of truth over prediction."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import metrics as M
from mwmjax import plan as P
from mwmjax.data.samples import RolloutSamples
from mwmjax.data.transforms import to_uint8
from mwmjax.errors import MWMError
from mwmjax.evaluate.common import batches, block, encode_jit, lpips_fn, markdown_table, select_rows, slug, summary
from mwmjax.evaluate.figures import rollout_strip, write_png
from mwmjax.files import write_json, write_text
from mwmjax.model import SamplerConfig, WorldModel

HORIZONS_S = (1, 2, 4, 8, 16)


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
    rows = select_rows(builder.index(ds, on_bad="skip", skipped=skipped), cfg.max_samples)
    runs = _rollout_runs(cfg, float(spec.fps))
    lp = lpips_fn(*lpips) if lpips is not None else None
    encode = encode_jit(wm)
    decode = jax.jit(lambda w, z: P.decode_frames(w, z))
    acc = {r["name"]: {"lpips": [[] for _ in r["frames"]], "psnr": [[] for _ in r["frames"]], "ssim": [[] for _ in r["frames"]],
                       "ms": [], "compile_s": None, "pred_u8": [[] for _ in r["frames"]], "true_u8": [[] for _ in r["frames"]],
                       "strips": []} for r in runs}
    key = jax.random.PRNGKey(cfg.seed)
    for bi, (batch, n) in enumerate(batches(ds, builder, rows, cfg.batch_size)):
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
            z = block(exe(*args))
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
            entry = {"frames": f, "psnr": summary(a["psnr"][hi]), "ssim": summary(a["ssim"][hi]),
                     "lpips": summary(a["lpips"][hi]) if lp is not None else {"mean": None, "reason": "no LPIPS weights"}}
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
                results["runs"][run["name"]]["figure"] = str(write_png(out / f"rollout_{slug(run['name'])}.png", fig).name)
        write_json(out / "rollout.json", results)
        write_text(out / "rollout.md", rollout_markdown(results))
    return results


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
