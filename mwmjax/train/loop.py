"""The training runner shared by both stages: data, one compiled step, progress, metrics,
sample grids, evaluation hook, atomic checkpoints and exact resume.

Per-step randomness is `fold_in(base_key, step)` and the data order is a function of (seed,
position), so a run resumed from a checkpoint continues bit-for-bit.

Outputs in the run directory: `metrics.jsonl`, `samples/step_XXXXXX.png` (context | prediction |
truth), `checkpoint.safetensors` (resume), `model.safetensors` (the world model to evaluate and
plan with: Stage I's EMA weights; Stage II's backbone with the adapters merged) and, for Stage II,
`adapter/` (peft format).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit, lora
from mwmjax.data import AccSamples, BatchIterator, Stage1Samples
from mwmjax.data.transforms import encode_image, to_uint8
from mwmjax.errors import MWMError
from mwmjax.files import write_bytes
from mwmjax.model import SamplerConfig, WorldModel, load_model, save_model
from mwmjax.train import acc, checkpoint, parallel, stage1
from mwmjax.train import config as C


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=not enabled, dynamic_ncols=True, leave=True)


def _append_jsonl(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def _to_device(batch: dict, mesh) -> dict:
    batch = {k: v for k, v in batch.items() if k not in ("traj", "t")}
    if mesh is not None and mesh.shape["data"] > 1:
        return parallel.shard_batch(batch, mesh)
    return {k: jnp.asarray(v) for k, v in batch.items()}


def write_grid(path: Path, rows: list[list[np.ndarray]]) -> None:
    """PNG of image rows (each (H, W, 3) in [−1, 1]), 2-pixel white gutters, written atomically."""
    import cv2

    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    canvas = np.full((len(rows) * (h + 2), ncol * (w + 2), 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            canvas[i * (h + 2): i * (h + 2) + h, j * (w + 2): j * (w + 2) + w] = to_uint8(im)
    scale = max(1, 96 // h)
    canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    write_bytes(path, encode_image(canvas, ".png"))


def sample_rows(wm: WorldModel, obs, actions, rel_t, truth, key, steps: int, n: int = 4):
    """Rows of context | DDIM-`steps` prediction | truth for the first n samples of a batch."""
    n = min(n, obs.shape[0])
    ctx = wm.encode(jnp.asarray(obs[:n]))
    pred = wm.decode(wm.predict(ctx, jnp.asarray(actions[:n]), jnp.asarray(rel_t[:n]), key, SamplerConfig("ddim", steps)))
    return [[*np.asarray(obs[i]), np.asarray(pred[i]), np.asarray(truth[i])] for i in range(n)]


def _initial_params(cfg: dict, model_cfg: cdit.CDiTConfig, key):
    init = cfg.get("init") or {}
    if not init:
        return cdit.init(key, model_cfg)
    if "nwm" in init:
        from mwmjax.checkpoints.nwm import load_nwm

        params, loaded = load_nwm(init["nwm"], which=init.get("which", "ema"), num_heads=model_cfg.num_heads)
        if loaded.to_dict() | {"dtype": model_cfg.dtype} != model_cfg.to_dict():
            raise MWMError(f"NWM checkpoint {init['nwm']} is a {loaded} but the config asks for {model_cfg}")
        return params
    if "world_model" in init:
        wm, _ = load_model(init["world_model"])
        return wm.params
    raise MWMError(f"init must be empty, {{nwm: PATH}} or {{world_model: PATH}}, got {init}")


def _drive(stage: str, run_dir: Path, cfg: dict, ds, builder, batch_size: int, num_workers: int, *, state, base_key,
           step: int, it_state, total: int, mesh, step_call, world_model, truth_key: str, sample_steps: int,
           prepare=lambda hb: hb, progress: bool, eval_fn):
    """The loop both stages share: batches -> compiled step -> metrics, sample grids, evaluation
    hook and checkpoints. step_call(state, device_batch, key) -> (state, metrics);
    world_model(state) -> WorldModel for samples / evaluation. Returns (state, step, last metrics)."""
    lg, last = cfg["log"], {}
    with BatchIterator(ds, builder, batch_size, seed=cfg["seed"], num_workers=num_workers) as it:
        if it_state is not None:
            it.load_state_dict(it_state)
        bar = _progress(total, step, stage, progress)
        t0, n0 = time.perf_counter(), step
        while step < total:
            hb = prepare(next(it))
            state, m = step_call(state, _to_device(hb, mesh), jax.random.fold_in(base_key, step))
            step += 1
            if step % lg["every"] == 0 or step == total:
                last = {k: float(v) for k, v in m.items()}
                rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)
                _append_jsonl(run_dir / "metrics.jsonl", {"step": step, **last, "steps_per_s": rate})
                bar.set_postfix(loss=f"{last['loss']:.4f}", it_s=f"{rate:.2f}")
            bar.update(1)
            wm = None
            if lg["sample_every"] and (step % lg["sample_every"] == 0 or step == total):
                wm = world_model(state)
                rows = sample_rows(wm, np.asarray(hb["obs"]), np.asarray(hb["actions"][:, 0]), np.asarray(hb["rel_t"][:, 0]),
                                   np.asarray(hb[truth_key][:, 0]), jax.random.PRNGKey(step), sample_steps)
                write_grid(run_dir / "samples" / f"step_{step:06d}.png", rows)
            if eval_fn is not None and lg["eval_every"] and step % lg["eval_every"] == 0:
                _append_jsonl(run_dir / "metrics.jsonl", {"step": step, "eval": eval_fn(wm or world_model(state), step)})
            if step % lg["ckpt_every"] == 0 or step == total:
                checkpoint.save(run_dir, stage=stage, step=step, state=state, key=base_key,
                                iterator_state=it.state_dict(), config=cfg)
        bar.close()
    return state, step, last


def run_stage1(cfg: dict, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
               eval_fn: Callable | None = None) -> dict:
    """Stage I pretraining. Returns {"step", "last": last metrics, "model": path}."""
    cfg = C.load_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model_cfg = C.model_config(cfg)
    tok_params, tok_cfg = C.tokenizer(cfg)
    ds, spec = C.dataset(cfg, "train")
    d, t = cfg["data"], cfg["train"]
    builder = Stage1Samples(spec, context_size=model_cfg.context_size, goals_per_obs=d["goals_per_obs"],
                            min_goal_offset=d["min_goal_offset"], max_goal_offset=d["max_goal_offset"],
                            len_traj_pred=d["len_traj_pred"])
    train_cfg = stage1.Stage1Config(lr=t["lr"], weight_decay=t["weight_decay"], clip_norm=t["clip_norm"],
                                    warmup=t["warmup"], total_steps=t["steps"], lr_schedule=t["lr_schedule"],
                                    ema_decay=t["ema_decay"])
    base_key = jax.random.PRNGKey(cfg["seed"])
    if resume:
        state, base_key, step, it_state = checkpoint.load(run_dir, stage="stage1", config=cfg)
    else:
        state, step, it_state = stage1.init_state(_initial_params(cfg, model_cfg, jax.random.fold_in(base_key, 1_000_003))), 0, None
    mesh = parallel.make_mesh(t["devices"]) if t["devices"] != 1 else None
    if mesh is not None:
        state = parallel.put_tree(state, parallel.param_shardings(state, mesh, fsdp=t["fsdp"]))
    step_fn = stage1.make_train_step(model_cfg, train_cfg, tok_cfg)
    total = t["steps"] if max_steps is None else min(t["steps"], max_steps)
    state, step, last = _drive(
        "stage1", run_dir, cfg, ds, builder, t["batch_size"], d["num_workers"], state=state, base_key=base_key,
        step=step, it_state=it_state, total=total, mesh=mesh,
        step_call=lambda st, batch, key: step_fn(st, batch, key, tok_params),
        world_model=lambda st: WorldModel(st["ema"], model_cfg, tok_params, tok_cfg, spec.name),
        truth_key="goals", sample_steps=cfg["log"]["sample_steps"], progress=progress, eval_fn=eval_fn)
    wm = WorldModel(jax.device_get(state["ema"]), model_cfg, tok_params, tok_cfg, spec.name)
    save_model(run_dir / "model.safetensors", wm, extra={"stage": "stage1", "step": step, "config": cfg})
    return {"step": step, "last": last, "model": str(run_dir / "model.safetensors"), "state": state}


def _lpips_for(cfg: dict):
    from mwmjax.lpips import LPIPSConfig, load_lpips

    if cfg["acc"]["loss"] != "lpips":
        return None, LPIPSConfig(cfg["lpips"]["net"])
    lp = cfg["lpips"]
    return load_lpips(lp["net"], lp.get("path"), lp.get("lin_path"))


def acc_config(cfg: dict) -> acc.ACCConfig:
    a, lc = cfg["acc"], cfg["lora"]
    return acc.ACCConfig(lr=a["lr"], weight_decay=a["weight_decay"], clip_norm=a["clip_norm"], total_steps=a["steps"],
                         train_steps=a["train_steps"], context_state=a["context_state"], loss=a["loss"],
                         lora=lora.LoRAConfig(r=lc["r"], alpha=float(lc["alpha"]), dropout=lc["dropout"],
                                              target_modules=tuple(lc["target_modules"])))


def _base_model(cfg: dict) -> WorldModel:
    init = cfg.get("init") or {}
    if "world_model" in init:
        return load_model(init["world_model"])[0]
    if "nwm" in init:
        model_cfg = C.model_config(cfg)
        tok_params, tok_cfg = C.tokenizer(cfg)
        return WorldModel(_initial_params(cfg, model_cfg, None), model_cfg, tok_params, tok_cfg, cfg["data"]["dataset"])
    raise MWMError("ACC post-training needs a base model: init: {world_model: runs/stage1/model.safetensors} "
                   "or init: {nwm: PATH_TO_NWM_CHECKPOINT} (+ tokenizer)")


def run_acc(cfg: dict, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
            eval_fn: Callable | None = None) -> dict:
    """Stage II ACC + ICSD post-training of LoRA adapters on a frozen base model."""
    cfg = C.load_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    base = _base_model(cfg)
    ds, spec = C.dataset(cfg, "train")
    d, a = cfg["data"], cfg["acc"]
    acfg = acc_config(cfg)
    lpips_params, lpips_cfg = _lpips_for(cfg)
    builder = AccSamples(spec, context_size=base.cfg.context_size, num_future=d["num_future"], window=d["window"])
    base_key = jax.random.PRNGKey(cfg["seed"])
    if resume:
        state, base_key, step, it_state = checkpoint.load(run_dir, stage="acc", config=cfg)
    else:
        state, step, it_state = acc.init_state(jax.random.fold_in(base_key, 7), base.params, acfg), 0, None
    frozen = {"params": base.params, "tok_params": base.tok_params, "lpips": lpips_params}
    mesh = parallel.make_mesh(a["devices"]) if a["devices"] != 1 else None
    if mesh is not None:
        state = parallel.put_tree(state, parallel.param_shardings(state, mesh))
        frozen = parallel.put_tree(frozen, parallel.param_shardings(frozen, mesh))
    step_fn = acc.make_acc_step(base.cfg, acfg, base.tok_cfg, lpips_cfg)
    total = a["steps"] if max_steps is None else min(a["steps"], max_steps)

    def rename(hb):
        hb["actions"] = hb.pop("deltas")
        return hb

    state, step, last = _drive(
        "acc", run_dir, cfg, ds, builder, a["batch_size"], d["num_workers"], state=state, base_key=base_key,
        step=step, it_state=it_state, total=total, mesh=mesh,
        step_call=lambda st, batch, key: step_fn(st, batch, key, frozen),
        world_model=lambda st: base.replace(params=acc.merged_params(base.params, st["lora"], acfg)),
        truth_key="targets", sample_steps=acfg.train_steps, prepare=rename, progress=progress, eval_fn=eval_fn)
    adapters = jax.device_get(state["lora"])
    lora.save_peft(run_dir / "adapter", adapters, acfg.lora, base.params)
    merged = base.replace(params=jax.device_get(acc.merged_params(base.params, adapters, acfg)))
    save_model(run_dir / "model.safetensors", merged, extra={"stage": "acc", "step": step, "config": cfg})
    return {"step": step, "last": last, "model": str(run_dir / "model.safetensors"), "state": state}
