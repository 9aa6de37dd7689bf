"""The training runner shared by both stages: data, one compiled step, progress, metrics,
sample grids, evaluation hook, atomic checkpoints and exact resume.

Per-step randomness is `fold_in(base_key, step)` and the data order is a function of (seed,
position), so a run resumed from a checkpoint continues bit-for-bit.

`stage1_trainable` / `acc_trainable` build a stage's pieces (`Trainable`: data, initial state, the
pure update with its static setup, shared values and traced settings, the outputs); `run_stage1`
/ `run_acc` drive one run from them and `mwmjax.train.sweep` stacks K.

Several processes (mwmjax.distributed): the mesh spans them, each process builds only its rows
of every batch (the same iterator, `BatchIterator(rows=...)`: a sample is a function of its seed
and position, so the global batch is the one a single process builds), and process 0 alone
writes the outputs below; every process reads the checkpoint on resume.

Outputs in the run directory: `metrics.jsonl`, `samples/step_XXXXXX.png` (context | prediction |
truth), `checkpoint.safetensors` (resume), `model.safetensors` (the world model to evaluate and
plan with: Stage I's EMA weights; Stage II's backbone with the adapters merged) and, for Stage II,
`adapter/` (peft format).
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit, config, distributed
from mwmjax.checkpoints.peft import save_peft
from mwmjax.compilation import CompileTimer
from mwmjax.data import AccSamples, BatchIterator, FrameSamples, Stage1Samples
from mwmjax.data.latents import RENAME, cached_latents, encode_dataset, latent_batch
from mwmjax.data.transforms import to_uint8
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.files import write_json
from mwmjax.model import WorldModel, load_model, save_model
from mwmjax.tokenizer import tokenizer_encode
from mwmjax.train import acc, checkpoint, guard, parallel, stage1
from mwmjax.train.config import RunConfig, dataset, load_config, tokenizer
from mwmjax.train.sinks import TensorBoardWriter, append_jsonl


def progress_bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=not enabled, dynamic_ncols=True, leave=True)


SECTIONS = {"stage1": "train", "acc": "acc", "vae": "vae"}  # a stage's section of the run config


def nonfinite_error(stage: str, cfg: RunConfig, record: dict, where: str) -> MWMError:
    """The error that stops a run whose step `record["first"]` was not finite (a guard record,
    mwmjax.train.guard); `where` says what was kept."""
    sec = SECTIONS[stage]
    c = getattr(cfg, sec)
    clip = c.clip_norm if c.clip_norm is None else format(c.clip_norm, "g")
    return MWMError(
        f"{stage}: the {guard.describe(record['what'])} became non-finite (NaN or Inf) at step {int(record['first'])}, "
        f"so training stopped; {where}. Lower the learning rate (--set {sec}.lr=..., now {c.lr:g}) or clip the "
        f"gradients (--set {sec}.clip_norm=1.0, now {clip}), then train again; or pass --on-nonfinite skip "
        "to drop such updates and go on")


def _to_device(batch: dict, mesh, batch_size: int) -> dict:
    """A host batch (this process's rows of a global batch of `batch_size`) on the mesh."""
    batch = {k: v for k, v in batch.items() if k not in ("traj", "t")}
    if mesh is not None and mesh.size > 1:
        return parallel.shard_batch(batch, mesh, batch_size)
    return {k: jnp.asarray(v) for k, v in batch.items()}


def grid_inputs(state, hb: dict, device_batch: dict, lead: int = 0):
    """What a sample grid reads, on this host: (state, batch) as they are for one process; with
    several, host copies of the state and of the first 4 rows of the global batch (axis `lead`
    is the batch axis) — collectives, so every process calls this at the same step."""
    if distributed.process_count() == 1:
        return state, hb
    first = {k: v[(slice(None),) * lead + (slice(0, 4),)] for k, v in device_batch.items() if np.ndim(v) > lead}
    return distributed.to_host((state, first))


def write_grid(path: Path, rows: list[list[np.ndarray]], title: str = "", caption: str = "") -> None:
    """PNG of image rows (each (H, W, 3) in [−1, 1]), 2-pixel white gutters, under a band of
    `title` and `caption` (what the columns are) when given; written atomically."""
    import cv2

    from mwmjax.evaluate.figures import Figure, titled, write_png

    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    canvas = np.full((len(rows) * (h + 2), ncol * (w + 2), 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            canvas[i * (h + 2): i * (h + 2) + h, j * (w + 2): j * (w + 2) + w] = to_uint8(im)
    scale = max(1, 96 // h)
    canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    write_png(path, titled(Figure(canvas), title, caption) if title or caption else canvas)


def grid_rows(wm: WorldModel, obs, actions, rel_t, truth, key, steps: int, n: int = 4):
    """Rows of context | DDIM-`steps` prediction | truth for the first n samples of a batch."""
    n = min(n, obs.shape[0])
    ctx = wm.encode(jnp.asarray(obs[:n]))
    pred = wm.decode(wm.predict(ctx, jnp.asarray(actions[:n]), jnp.asarray(rel_t[:n]), key, SamplerConfig("ddim", steps)))
    return [[*np.asarray(obs[i]), np.asarray(pred[i]), np.asarray(truth[i])] for i in range(n)]


def _initial_params(cfg: RunConfig, model_cfg: cdit.CDiTConfig, key):
    init = cfg.init
    if init.nwm:
        from mwmjax.checkpoints.nwm import load_nwm

        params, loaded = load_nwm(init.nwm, which=init.which, num_heads=model_cfg.num_heads)
        if loaded.to_dict() | {"dtype": model_cfg.dtype} != model_cfg.to_dict():
            raise MWMError(f"NWM checkpoint {init.nwm} is a {loaded} but the config asks for {model_cfg}")
        return params
    if init.world_model:
        wm, _ = load_model(init.world_model)
        return wm.params
    return cdit.init(key, model_cfg)


def _identity(batch: dict) -> dict:
    return batch


@dataclasses.dataclass(frozen=True)
class StageRun:
    """What the loop needs from a stage: its data, its compiled step and its sample grids."""

    stage: str  # "stage1" | "acc" | "vae": the checkpoint's tag and the progress bar's label
    dataset: Any
    builder: Any  # a sample builder (mwmjax.data.samples)
    batch_size: int
    total: int  # run until this many steps in all
    step: Callable | None  # (state, device batch, key) -> (state, metrics)
    grid: Callable  # (state, host batch, step) -> image rows for samples/step_XXXXXX.png
    world_model: Callable | None = None  # state -> WorldModel, for the evaluation hook
    caption: str = ""  # what the sample grid's columns are, under its title
    prepare: Callable = _identity  # host batch -> the batch `step` takes


@dataclasses.dataclass(frozen=True)
class Trainable:
    """A Stage I or ACC run before it starts, in the pieces `mwm train` (one run) and `mwm sweep`
    (K runs stacked, `mwmjax.train.sweep`) both use. The update is one pure function,
    `update(state, batch, key, shared, setup, hypers) -> (state, metrics)`: a run compiles it for
    itself, a sweep vmaps it over the run axis. Everything here but the per-run values (seed,
    `hypers_of`, what `finish` writes) is shared by every run of a sweep group."""

    run: StageRun  # data, batch size, steps, sample grids (its step is bound by the caller)
    setup: Any  # Stage1Setup | ACCSetup: the static configs the compiled update is specialised on
    update: Callable  # stage1.train_step | acc.acc_step
    shared: Any  # what the update reads and never changes: tokenizer params | acc.Frozen
    hypers_of: Callable  # RunConfig -> its traced float settings (Stage1Hypers | ACCHypers)
    fresh: Callable  # base key -> the initial state
    finish: Callable  # (cfg, state, run_dir, step) -> the path of the world model written


def _model_grid(world_model: Callable, truth_key: str, steps: int) -> Callable:
    """Sample grids of a world model: context | DDIM-`steps` prediction | truth (a pre-encoded
    batch, with `*_latents` fields, is decoded for the picture)."""
    def grid(state, hb, step):
        wm = world_model(state)

        def images(key):
            if key in hb:
                return np.asarray(hb[key][:4])
            return np.asarray(wm.decode(jnp.asarray(hb[RENAME[key]][:4])))

        return grid_rows(wm, images("obs"), np.asarray(hb["actions"][:, 0]), np.asarray(hb["rel_t"][:, 0]),
                         images(truth_key)[:, 0], jax.random.PRNGKey(step), steps)
    return grid


def _latent_cache(cfg: RunConfig, ds, tok_params, tok_cfg, log=print):
    """ds pre-encoded through the tokenizer into cfg.data.latents (reused while the tokenizer,
    its weights and the data settings are unchanged), or ds itself when no cache is configured."""
    path = cfg.data.latents
    if not path:
        return ds, _identity
    weights = None
    if tok_cfg.vae_path:
        files = sorted(Path(tok_cfg.vae_path).glob("*")) if Path(tok_cfg.vae_path).is_dir() else [Path(tok_cfg.vae_path)]
        weights = [[f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in files]
    tag = {"tokenizer": config.to_dict(tok_cfg), "weights": weights,
           "data": {k: v for k, v in config.to_dict(cfg.data).items() if k not in ("latents", "num_workers")}}
    enc = jax.jit(lambda x: tokenizer_encode(tok_params, tok_cfg, x))
    # every process encodes (on its own devices) and process 0 writes the cache
    lds = cached_latents(path, tag, lambda: encode_dataset(ds, lambda x: enc(jnp.asarray(x))), log=log,
                         save=distributed.is_writer())
    return lds, latent_batch


@dataclasses.dataclass(frozen=True)
class Start:
    """Where a run starts: a fresh state at step 0, or a checkpoint's state and iterator."""

    state: Any
    key: jax.Array  # the run's base key; step i uses fold_in(key, i)
    step: int = 0
    iterator: dict | None = None


def _start(cfg: RunConfig, run_dir: Path, stage: str, resume: bool, fresh: Callable) -> Start:
    key = jax.random.PRNGKey(cfg.seed)
    if resume:
        state, key, step, it_state = checkpoint.load(run_dir, stage=stage, config=config.to_dict(cfg),
                                                     complete=lambda saved: config.to_dict(load_config(saved)))
        return Start(state, key, step, it_state)
    return Start(fresh(key), key)


@contextlib.contextmanager
def stop_requests():
    """SIGTERM / SIGINT as a request to stop (a preempted TPU VM or batch job, Ctrl-C): the handler
    only records the signal's name in the yielded list, so the loop can finish its step and write a
    checkpoint first; a second signal acts at once (the previous handler). Installed only in the
    main thread (the only one Python delivers signals to); restored on exit."""
    got: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

    def handler(signum, frame):
        if got:  # asked twice: stop now
            prev = previous[signum]
            if callable(prev):
                return prev(signum, frame)
            raise KeyboardInterrupt
        got.append(signal.Signals(signum).name)

    for s in previous:
        signal.signal(s, handler)
    try:
        yield got
    finally:
        for s, prev in previous.items():
            signal.signal(s, prev)


class MetricsLog:
    """A run's metrics rows: `metrics.jsonl` always, TensorBoard event files in `tensorboard/`
    too when `log.tensorboard` is set (mwmjax.train.sinks); nothing on a process other than 0."""

    def __init__(self, run_dir: Path, tensorboard: bool):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.write = distributed.is_writer()  # with several processes, process 0 writes
        self.tb = TensorBoardWriter(Path(run_dir) / "tensorboard") if tensorboard and self.write else None

    def __call__(self, row: dict) -> None:
        if not self.write:
            return
        append_jsonl(self.path, row)
        if self.tb is not None:
            self.tb.add(row)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _guarded(state, stage: str, cfg: RunConfig, skip: bool, kept: str, bar) -> dict:
    """The guard record of `state` (host copy); under "stop", the error of a non-finite step."""
    record = distributed.to_host(state["guard"])
    if record["first"] >= 0 and not skip:
        bar.close()
        raise nonfinite_error(stage, cfg, record, kept)
    return record


def _drive(run: StageRun, start: Start, cfg: RunConfig, run_dir: Path, mesh, *, progress: bool, eval_fn):
    """The loop both stages share: batches -> compiled step -> metrics, sample grids, evaluation
    hook and checkpoints. Returns (state, step, last metrics, seconds spent compiling the step)."""
    lg, last, state, step = cfg.log, {}, start.state, start.step
    compile_s = None
    saved = config.to_dict(cfg)
    skip = getattr(cfg, SECTIONS[run.stage]).on_nonfinite == "skip"
    kept = (f"the checkpoint in {run_dir} (step {start.step}) and the model there are as they were" if start.step
            else f"no checkpoint or model was written to {run_dir}")
    rows = parallel.batch_rows(mesh, run.batch_size) if mesh is not None else None
    writer, who = distributed.is_writer(), distributed.tag()
    with stop_requests() as signals, BatchIterator(run.dataset, run.builder, run.batch_size, seed=cfg.seed,
                                                    num_workers=cfg.data.num_workers, rows=rows) as it, \
            contextlib.closing(MetricsLog(run_dir, lg.tensorboard)) as emit:
        if start.iterator is not None:
            it.load_state_dict(start.iterator)
        bar = progress_bar(run.total, step, run.stage, progress and writer)
        t0, n0 = time.perf_counter(), step
        while step < run.total:
            hb = run.prepare(next(it))
            batch = _to_device(hb, mesh, run.batch_size)
            args = (state, batch, jax.random.fold_in(start.key, step))
            if compile_s is None:  # the first call compiles the step (or loads it from the compile cache)
                with CompileTimer() as ct:
                    state, m = jax.block_until_ready(run.step(*args))
                compile_s = ct.seconds
                emit({"step": step + 1, "compile_s": compile_s})
                bar.write(f"{who}{run.stage}: step compiled in {compile_s:.1f} s", file=sys.stderr)
            else:
                state, m = run.step(*args)
            step += 1
            logs = step % lg.every == 0 or step == run.total
            grid = lg.sample_every and (step % lg.sample_every == 0 or step == run.total)
            evals = eval_fn is not None and lg.eval_every and step % lg.eval_every == 0
            # the guard is read where the device is read anyway, before anything is written
            if logs or grid or evals:
                record = _guarded(state, run.stage, cfg, skip, kept, bar)
            if logs:
                last = {k: float(v) for k, v in distributed.to_host(m).items()}
                rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)
                skipped = {"skipped": int(record["skipped"])} if skip else {}
                emit({"step": step, **last, **skipped, "steps_per_s": rate})
                bar.set_postfix(loss=f"{last['loss']:.4f}", it_s=f"{rate:.2f}", **skipped)
            bar.update(1)
            if grid:
                gs, gb = grid_inputs(state, hb, batch)
                if writer:
                    write_grid(run_dir / "samples" / f"step_{step:06d}.png", run.grid(gs, gb, step),
                               f"{run.stage} | step {step}", run.caption)
            if evals:  # with several processes, each evaluates a host copy of the model on its own
                st = state if distributed.process_count() == 1 else distributed.to_host(state)
                emit({"step": step, "eval": eval_fn(run.world_model(st), step)})
            stop = distributed.any_process(signals)  # a signal up to here stops after this step, every process alike
            if step % lg.ckpt_every == 0 or step == run.total or stop:
                if not (logs or grid or evals):
                    _guarded(state, run.stage, cfg, skip, kept, bar)
                checkpoint.save(run_dir, stage=run.stage, step=step, state=state, key=start.key,
                                iterator_state=it.state_dict(), config=saved)
                kept = f"the checkpoint in {run_dir} (step {step}) and the model there are as they were"
            if stop and step < run.total:
                bar.close()
                by = signals[0] if signals else "a signal to another process"
                raise MWMError(f"{run.stage} stopped by {by} after step {step} of {run.total}; the checkpoint in "
                               f"{run_dir} holds it: continue with --resume (the same run, bit for bit)")
        bar.close()
    return state, step, last, compile_s or 0.0


def _mesh(devices: int):
    """The run's mesh: `devices` of each process; None for one device of one process."""
    return parallel.make_mesh(devices) if devices != 1 or distributed.process_count() > 1 else None


def _finish(tr: Trainable, cfg: RunConfig, state, run_dir: Path, step: int) -> str:
    """Write the run's model (process 0, from a host copy of the state) -> its path, on every
    process once written: the barrier at the end of a run of several processes."""
    state = distributed.to_host(state)
    return distributed.from_process0(tr.finish(cfg, state, run_dir, step) if distributed.is_writer() else None)


def stage1_trainable(cfg: RunConfig) -> Trainable:
    """Stage I of `cfg` (a RunConfig) as its pieces: data, initial state, update, outputs."""
    model_cfg, t, d = cfg.model, cfg.train, cfg.data
    tok_params, tok_cfg = tokenizer(cfg)
    ds, spec = dataset(cfg, "train")
    ds, prepare = _latent_cache(cfg, ds, tok_params, tok_cfg)
    builder = Stage1Samples(spec, context_size=model_cfg.context_size, goals_per_obs=d.goals_per_obs,
                            min_goal_offset=d.min_goal_offset, max_goal_offset=d.max_goal_offset,
                            len_traj_pred=d.len_traj_pred)

    def wm_of(st):
        return WorldModel(st["ema"], model_cfg, tok_params, tok_cfg, spec)

    def finish(run_cfg, state, run_dir, step):
        wm = WorldModel(jax.device_get(state["ema"]), model_cfg, tok_params, tok_cfg, spec)
        path = Path(run_dir) / "model.safetensors"
        save_model(path, wm, extra={"stage": "stage1", "step": step, "config": config.to_dict(run_cfg)})
        return str(path)

    run = StageRun("stage1", ds, builder, t.batch_size, t.steps, step=None,
                   grid=_model_grid(wm_of, "goals", cfg.log.sample_steps), world_model=wm_of, prepare=prepare,
                   caption=f"a row per sample: its context frames | EMA prediction (DDIM {cfg.log.sample_steps}) | truth")
    return Trainable(run, stage1.Stage1Setup(model_cfg, tok_cfg, t), stage1.train_step, tok_params,
                     lambda c: stage1.Stage1Hypers.of(c.train),
                     lambda key: stage1.init_state(_initial_params(cfg, model_cfg, jax.random.fold_in(key, 1_000_003))),
                     finish)


def _total(run: StageRun, max_steps: int | None) -> StageRun:
    return run if max_steps is None else dataclasses.replace(run, total=min(run.total, max_steps))


def run_stage1(cfg, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
               eval_fn: Callable | None = None) -> dict:
    """Stage I pretraining (cfg: a RunConfig, a YAML path or a mapping).
    Returns {"step", "last": last metrics, "model": path, "state"}."""
    cfg = load_config(cfg)
    run_dir = Path(run_dir)
    if distributed.is_writer():
        run_dir.mkdir(parents=True, exist_ok=True)
    tr = stage1_trainable(cfg)
    start = _start(cfg, run_dir, "stage1", resume, tr.fresh)
    mesh, shared = _mesh(cfg.train.devices), tr.shared
    if mesh is not None:
        start = dataclasses.replace(start, state=parallel.put_tree(start.state, parallel.param_shardings(
            start.state, mesh, fsdp=cfg.train.fsdp)))
        shared = parallel.put_tree(shared, parallel.param_shardings(shared, mesh))
    step_fn, hypers = stage1.make_train_step(tr.setup), tr.hypers_of(cfg)
    run = dataclasses.replace(_total(tr.run, max_steps), step=lambda st, batch, key: step_fn(st, batch, key, shared, hypers))
    state, step, last, compile_s = _drive(run, start, cfg, run_dir, mesh, progress=progress, eval_fn=eval_fn)
    return {"step": step, "last": last, "model": _finish(tr, cfg, state, run_dir, step), "state": state,
            "compile_s": compile_s}


def _lpips_for(cfg: RunConfig):
    from mwmjax.lpips import LPIPSConfig, canonical_net

    if cfg.acc.loss != "lpips":
        return None, LPIPSConfig(canonical_net(cfg.lpips.net))
    return cfg.lpips.load()


def _base_model(cfg: RunConfig) -> WorldModel:
    if cfg.init.world_model:
        return load_model(cfg.init.world_model)[0]
    if cfg.init.nwm:
        tok_params, tok_cfg = tokenizer(cfg)
        return WorldModel(_initial_params(cfg, cfg.model, None), cfg.model, tok_params, tok_cfg, cfg.data.dataset)
    raise MWMError("ACC post-training needs a base model: init: {world_model: runs/stage1/model.safetensors} "
                   "or init: {nwm: PATH_TO_NWM_CHECKPOINT} (+ tokenizer)")


def _rename_deltas(hb: dict) -> dict:
    hb = dict(hb)
    hb["actions"] = hb.pop("deltas")
    return hb


def acc_trainable(cfg: RunConfig) -> Trainable:
    """Stage II of `cfg` (a RunConfig) as its pieces: data, initial adapters, update, outputs."""
    base = _base_model(cfg)
    ds, spec = dataset(cfg, "train")
    ds, to_latents = _latent_cache(cfg, ds, base.tok_params, base.tok_cfg)
    a, d = cfg.acc, cfg.data
    lpips_params, lpips_cfg = _lpips_for(cfg)
    builder = AccSamples(spec, context_size=base.cfg.context_size, num_future=d.num_future, window=d.window, gap=d.gap,
                         actions=d.acc_actions)

    def wm_of(st):
        return base.replace(params=acc.merged_params(base.params, st["lora"], a))

    def finish(run_cfg, state, run_dir, step):
        ra = run_cfg.acc
        adapters = jax.device_get(state["lora"])
        save_peft(Path(run_dir) / "adapter", adapters, ra.lora, base.params)
        merged = base.replace(params=jax.device_get(acc.merged_params(base.params, adapters, ra)))
        path = Path(run_dir) / "model.safetensors"
        save_model(path, merged, extra={"stage": "acc", "step": step, "config": config.to_dict(run_cfg)})
        return str(path)

    run = StageRun("acc", ds, builder, a.batch_size, a.steps, step=None,
                   grid=_model_grid(wm_of, "targets", a.train_steps), world_model=wm_of,
                   caption=f"a row per sample: its context frames | prediction with the adapters (DDIM {a.train_steps}) | truth",
                   prepare=lambda hb: _rename_deltas(to_latents(hb)))
    return Trainable(run, acc.ACCSetup(base.cfg, base.tok_cfg, a, lpips_cfg), acc.acc_step,
                     acc.Frozen(base.params, base.tok_params, lpips_params), lambda c: acc.ACCHypers.of(c.acc),
                     lambda key: acc.init_state(jax.random.fold_in(key, 7), base.params, a), finish)


def run_acc(cfg, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
            eval_fn: Callable | None = None) -> dict:
    """Stage II ACC + ICSD post-training of LoRA adapters on a frozen base model."""
    cfg = load_config(cfg)
    run_dir = Path(run_dir)
    if distributed.is_writer():
        run_dir.mkdir(parents=True, exist_ok=True)
    tr = acc_trainable(cfg)
    start = _start(cfg, run_dir, "acc", resume, tr.fresh)
    frozen = tr.shared
    mesh = _mesh(cfg.acc.devices)
    if mesh is not None:
        start = dataclasses.replace(start, state=parallel.put_tree(start.state, parallel.param_shardings(start.state, mesh)))
        frozen = parallel.put_tree(frozen, parallel.param_shardings(frozen, mesh))
    step_fn, hypers = acc.make_acc_step(tr.setup), tr.hypers_of(cfg)
    run = dataclasses.replace(_total(tr.run, max_steps), step=lambda st, batch, key: step_fn(st, batch, key, frozen, hypers))
    state, step, last, compile_s = _drive(run, start, cfg, run_dir, mesh, progress=progress, eval_fn=eval_fn)
    return {"step": step, "last": last, "model": _finish(tr, cfg, state, run_dir, step), "state": state,
            "compile_s": compile_s}


def _frames(ds, n: int, seed: int) -> np.ndarray:
    """n frames (n, H, W, 3) drawn without replacement (all if fewer) from every trajectory of ds."""
    rows = FrameSamples().index(ds)
    pick = np.random.default_rng(seed).permutation(len(rows))[:n]
    return np.stack([ds.frames(int(i), np.array([int(t)]))[0] for i, t in rows[np.sort(pick), :2]]).astype(np.float32)


def run_vae(cfg, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
            eval_fn: Callable | None = None) -> dict:
    """Train the SD-VAE-architecture tokenizer (the run config's `vae` section) on the data's
    frames, fit its latent shift and scale, and write it as a diffusers folder `run_dir/vae`
    (load it with `tokenizer: {kind: vae, vae_path: run_dir/vae}`). Held-out reconstruction
    PSNR and LPIPS go to `run_dir/vae_eval.json`."""
    from mwmjax import vae as V
    from mwmjax.checkpoints import diffusers
    from mwmjax.train import vae as TV

    if eval_fn is not None:
        raise MWMError("run_vae has no evaluation hook; its held-out reconstruction is measured at the end")
    if distributed.process_count() > 1:
        raise MWMError("the VAE tokenizer trains in one process: run `mwm train vae` without --coordinator "
                       "(and without JAX_COORDINATOR_ADDRESS or a multi-task SLURM / MPI launch)")
    cfg = load_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    v = cfg.vae
    arch = v.arch
    if v.init:
        init_params, arch = diffusers.load_vae(v.init)
    ds, _ = dataset(cfg, "train")
    size = ds.frames(0, np.array([0])).shape[1]
    if size % arch.downsample_factor or (v.crop or size) % arch.downsample_factor:
        raise MWMError(f"frames ({size}) and vae.crop ({v.crop}) must be multiples of the VAE's downsampling "
                       f"factor {arch.downsample_factor}")
    lpips_params, lpips_cfg = cfg.lpips.load()
    start = _start(cfg, run_dir, "vae", resume,
                   lambda key: TV.init_state(init_params if v.init else V.init_vae(jax.random.fold_in(key, 11), arch)))
    step_fn = TV.make_train_step(arch, v, lpips_cfg)
    recon = jax.jit(lambda p, x: jnp.clip(V.decode(p, arch, V.encode(p, arch, x)[0]), -1, 1))

    def grid(state, hb, step):
        x = np.asarray(hb["images"][:4])
        return [list(x), list(np.asarray(recon(state["params"], jnp.asarray(x))))]

    run = StageRun("vae", ds, FrameSamples(v.crop), v.batch_size, v.steps if max_steps is None else min(v.steps, max_steps),
                   step=lambda st, batch, key: step_fn(st, batch["images"], key, lpips_params), grid=grid,
                   caption="top: training frames; bottom: their reconstructions")
    state, step, last, compile_s = _drive(run, start, cfg, run_dir, None, progress=progress, eval_fn=None)
    params = jax.device_get(state["params"])
    shift, scale = TV.fit_latent_stats(params, arch, _frames(ds, v.fit_frames, cfg.seed))
    arch = dataclasses.replace(arch, shift_factor=shift, scaling_factor=scale)
    folder = diffusers.save_vae(run_dir / "vae", params, arch, sample_size=size)
    test, _ = dataset(cfg, "test")
    ev = TV.reconstruction_metrics(params, arch, _frames(test, v.eval_frames, cfg.seed + 1), lpips_params, lpips_cfg)
    write_json(run_dir / "vae_eval.json", {"step": step, "split": "test", **ev})
    return {"step": step, "last": last, "model": str(folder), "state": state, "eval": ev, "compile_s": compile_s}
