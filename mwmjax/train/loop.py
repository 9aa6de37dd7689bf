"""The training driver: the runs of a group advanced together by one compiled step, with their
data, metrics rows, sample grids, evaluation hook, atomic checkpoints and exact resume.

A group is K runs of one stage (mwmjax.train.stage) whose configs differ only in their seed and
traced settings. A run of `mwm train` is a group of one (`train`), held as its stage makes its
state and stepped by the stage's update under `jax.jit` (`Solo`); a sweep group stacks K runs on
a leading axis and steps them by the update vmapped over it (`mwmjax.train.sweep.Stacked`). The
loop (`drive`) is the same for both; a form says how its group is held:

    start(members, iterators, resume) -> (state, keys, step)   fresh, or from its checkpoint
    save(step, state, keys, iterators, members)                its checkpoint
    rows(batch_size) -> (local runs, iterator rows)            what this process builds
    place(state, keys, [hypers], shared)                       on its devices
    batch([host batch]) · step(state, batch, keys, step, hypers, shared) · view(tree, run)

Per-step randomness is `fold_in(base_key, step)` and the data order is a function of (seed,
position), so a run resumed from a checkpoint continues bit-for-bit.

Several processes (mwmjax.distributed): the mesh spans them, each process builds only its rows
of every batch (the same iterator, `BatchIterator(rows=...)`: a sample is a function of its seed
and position, so the global batch is the one a single process builds), and process 0 alone
writes the outputs below; every process reads the checkpoint on resume.

Outputs in a run's directory: `metrics.jsonl`, `samples/step_XXXXXX.png` (context | prediction |
truth), `checkpoint.safetensors` (resume; a sweep keeps its group's in `groups/<g>/`) and what its
stage writes at the end (mwmjax.train.stages): `model.safetensors` (the world model to evaluate
and plan with: Stage I's EMA weights; Stage II's backbone with the adapters merged) and, for
Stage II, `adapter/` (peft format); the VAE's diffusers folder `vae/` and `vae_eval.json`.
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

from mwmjax import config, distributed
from mwmjax.compilation import CompileTimer
from mwmjax.data import BatchIterator
from mwmjax.data.transforms import to_uint8
from mwmjax.errors import MWMError
from mwmjax.train import checkpoint, guard, parallel
from mwmjax.train.config import LogConfig, load_config
from mwmjax.train.sinks import TensorBoardWriter, append_jsonl
from mwmjax.train.stage import Stage
from mwmjax.train.stages import STAGES


def progress_bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=not enabled, dynamic_ncols=True, leave=True)


def nonfinite_error(stage: str, record: dict, where: str, section) -> MWMError:
    """The error that stops a run whose step `record["first"]` was not finite (a guard record,
    mwmjax.train.guard); `where` says what was kept; section: the stage's config section."""
    sec = STAGES[stage].section
    clip = section.clip_norm if section.clip_norm is None else format(section.clip_norm, "g")
    return MWMError(
        f"{stage}: the {guard.describe(record['what'])} became non-finite (NaN or Inf) at step {int(record['first'])}, "
        f"so training stopped; {where}. Lower the learning rate (--set {sec}.lr=..., now {section.lr:g}) or clip the "
        f"gradients (--set {sec}.clip_norm=1.0, now {clip}), then train again; or pass --on-nonfinite skip "
        "to drop such updates and go on")


def grid_inputs(state, hb: dict | None, device_batch: dict, lead: int = 0):
    """What a sample grid reads, on this host: (state, hb) as they are for one process; with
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


@dataclasses.dataclass(frozen=True)
class Member:
    """One run of a group."""

    name: str  # a sweep's name of the run (grid titles, messages); "" for a solo run
    seed: int  # its initial state, data order and per-step keys
    dir: Path  # its metrics.jsonl, samples/ and outputs
    section: Any  # its stage's section of its config: traced settings, on_nonfinite
    record: dict  # its whole config (config.to_dict): what its checkpoint and model record


def full_config(saved: dict) -> dict:
    """A saved config in its full form (the defaults of fields added since it was written)."""
    return config.to_dict(load_config(saved))


class Solo:
    """A group of one run, its state as the stage makes it, stepped by `jit(update)`; its
    checkpoint is the run's own, in its directory. mesh: None (one device of one process) or a
    ("data",) mesh its batch is split over (and, with the stage's fsdp, its state)."""

    lead = 0  # the batch axis of a device batch

    def __init__(self, stage: Stage, member: Member, mesh):
        def step(state, batch, key, shared, hypers):
            return stage.update(state, batch, key, shared, stage.setup, hypers)

        self.stage, self.mesh, self.dir, self.tag = stage, mesh, member.dir, stage.name
        self.label, self.resume_with = stage.name, "--resume (the same run, bit for bit)"
        self._step = jax.jit(step, donate_argnums=(0,))

    def start(self, members: list[Member], its: list, resume: bool):
        (m,) = members
        if resume:
            state, key, step, it_state = checkpoint.load(self.dir, stage=self.tag, config=m.record, complete=full_config)
            its[0].load_state_dict(it_state)
            return state, key, step
        key = jax.random.PRNGKey(m.seed)
        return self.stage.fresh(key), key, 0

    def save(self, step: int, state, keys, its: list, members: list[Member]) -> None:
        checkpoint.save(self.dir, stage=self.tag, step=step, state=state, key=keys, iterator_state=its[0].state_dict(),
                        config=members[0].record)

    def rows(self, batch_size: int):
        return range(1), parallel.batch_rows(self.mesh, batch_size) if self.mesh is not None else None

    def place(self, state, keys, hypers: list, shared):
        if self.mesh is not None:
            state = parallel.put_tree(state, parallel.param_shardings(state, self.mesh, fsdp=self.stage.fsdp))
            shared = parallel.put_tree(shared, parallel.param_shardings(shared, self.mesh))
        return state, keys, hypers[0], shared

    def batch(self, hbs: list) -> dict:
        """The run's host batch (this process's rows of it) on its device(s)."""
        batch = {k: v for k, v in hbs[0].items() if k not in ("traj", "t")}
        if self.mesh is not None and self.mesh.size > 1:
            return parallel.shard_batch(batch, self.mesh, self.stage.batch_size)
        return {k: jnp.asarray(v) for k, v in batch.items()}

    def step(self, state, batch, keys, step: int, hypers, shared):
        return self._step(state, batch, jax.random.fold_in(keys, step), shared, hypers)

    @staticmethod
    def view(tree, i: int):
        return tree


def _mesh(devices: int):
    """A solo run's mesh: `devices` of each process; None for one device of one process."""
    return parallel.make_mesh(devices) if devices != 1 or distributed.process_count() > 1 else None


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How a group's training ended."""

    state: Any  # the group's last state, in its form
    step: int
    last: list[dict]  # each run's last metrics row ({} for none)
    compile_s: float  # seconds spent compiling the step (or loading it from the compile cache)
    diverged: dict[int, dict]  # {run index: {"step", "what"}} of the runs the guard froze
    outputs: list[dict | None]  # what each run's stage wrote at the end (None: a diverged run)


def drive(stage: Stage, members: list[Member], form, log: LogConfig, num_workers: int, *, resume: bool,
          progress: bool, eval_fn: Callable | None = None) -> Outcome:
    """Train the group's runs to `stage.total` steps and write each one's outputs: batches ->
    compiled step -> metrics rows, sample grids, evaluation hook and checkpoints. A run whose
    step was not finite under on_nonfinite "stop" stops a solo run with an error (its last
    checkpoint kept); in a stacked group it freezes at its last finite state, gets a `diverged`
    row and no outputs, and the others go on."""
    if eval_fn is not None and stage.world_model is None:
        raise MWMError(f"{stage.name} has no evaluation hook")
    k, solo = len(members), isinstance(form, Solo)
    writer, who = distributed.is_writer(), distributed.tag()
    for m in members if writer else ():
        m.dir.mkdir(parents=True, exist_ok=True)
    skip = members[0].section.on_nonfinite == "skip"
    local, rows = form.rows(stage.batch_size)
    its = [BatchIterator(stage.dataset, stage.builder, stage.batch_size, seed=m.seed, num_workers=num_workers,
                         rows=rows) for m in members]
    emit = [MetricsLog(m.dir, log.tensorboard) for m in members]
    diverged: dict[int, dict] = {}
    last: list[dict] = [{} for _ in members]
    compile_s = None
    try:
        with stop_requests() as signals:
            state, keys, step = form.start(members, its, resume)
            saved_at = step
            state, keys, hypers, shared = form.place(state, keys, [m.section.hypers() for m in members], stage.shared)
            bar = progress_bar(stage.total, step, form.label, progress and writer)
            t0, n0 = time.perf_counter(), step

            def mark(record):  # runs the guard stopped (mwmjax.train.guard): an error alone, frozen in a group
                for i in range(k) if not skip else ():
                    r = form.view(record, i)
                    if r["first"] < 0 or i in diverged:
                        continue
                    if solo:
                        bar.close()
                        kept = (f"the checkpoint in {form.dir} (step {saved_at}) and the model there are as they were"
                                if saved_at else f"no checkpoint or model was written to {form.dir}")
                        raise nonfinite_error(stage.name, r, kept, members[i].section)
                    diverged[i] = {"step": int(r["first"]), "what": guard.describe(r["what"])}
                    emit[i]({"step": step, "diverged": diverged[i]})
                    bar.write(f"{who}sweep {stage.name}: run {members[i].name} diverged: its {diverged[i]['what']} became "
                              f"non-finite at step {diverged[i]['step']}; it stays frozen there, the others go on")

            while step < stage.total and len(diverged) < k:
                hbs = [stage.prepare(next(it)) if i in local else it.skip() for i, it in enumerate(its)]
                batch = form.batch(hbs)
                if compile_s is None:  # the first call compiles the step (or loads it from the compile cache)
                    with CompileTimer() as ct:
                        state, m = jax.block_until_ready(form.step(state, batch, keys, step, hypers, shared))
                    compile_s = ct.seconds
                    if solo:  # a sweep's rows are its runs' results; the compile is the group's
                        emit[0]({"step": step + 1, "compile_s": compile_s})
                        bar.write(f"{who}{stage.name}: step compiled in {compile_s:.1f} s", file=sys.stderr)
                else:
                    state, m = form.step(state, batch, keys, step, hypers, shared)
                step += 1
                logs = step % log.every == 0 or step == stage.total
                grid = log.sample_every and (step % log.sample_every == 0 or step == stage.total)
                evals = eval_fn is not None and log.eval_every and step % log.eval_every == 0
                if logs or grid or evals:  # the guard is read where the device is read anyway, before any write
                    record = distributed.to_host(state["guard"])
                    mark(record)
                live = [i for i in range(k) if i not in diverged]
                if logs:
                    m = distributed.to_host(m)
                    rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)  # steps of the group (and of each run)
                    for i in live:
                        last[i] = {n: float(v) for n, v in form.view(m, i).items()}
                        skipped = {"skipped": int(form.view(record, i)["skipped"])} if skip else {}
                        emit[i]({"step": step, **last[i], **skipped, "steps_per_s": rate})
                    if live:
                        skipped = {"skipped": sum(int(form.view(record, i)["skipped"]) for i in live)} if skip else {}
                        bar.set_postfix(loss=f"{np.mean([last[i]['loss'] for i in live]):.4f}", it_s=f"{rate:.2f}",
                                        **skipped)
                bar.update(1)
                if grid:
                    gs, gb = grid_inputs(state, None, batch, lead=form.lead)
                    for i in live if writer else ():
                        hb = hbs[i] if gb is None else form.view(gb, i)
                        title = " | ".join([stage.name, *([members[i].name] if members[i].name else []), f"step {step}"])
                        write_grid(members[i].dir / "samples" / f"step_{step:06d}.png",
                                   stage.grid(form.view(gs, i), hb, step), title, stage.caption)
                if evals:  # with several processes, each evaluates a host copy of the model on its own
                    st = state if distributed.process_count() == 1 else distributed.to_host(state)
                    for i in live:
                        emit[i]({"step": step, "eval": eval_fn(stage.world_model(form.view(st, i)), step)})
                stop = distributed.any_process(signals)  # a signal up to here stops after this step, every process alike
                if step % log.ckpt_every == 0 or step == stage.total or stop or len(diverged) == k:
                    if not (logs or grid or evals):
                        mark(distributed.to_host(state["guard"]))
                    form.save(step, state, keys, its, members)
                    saved_at = step
                if stop and step < stage.total:
                    bar.close()
                    by = signals[0] if signals else "a signal to another process"
                    raise MWMError(f"{form.label} stopped by {by} after step {step} of {stage.total}; the checkpoint "
                                   f"in {form.dir} holds it: continue with {form.resume_with}")
            mark(distributed.to_host(state["guard"]))  # a resumed group may have nothing left to run
            bar.close()
    finally:
        for closable in its + emit:
            closable.close()
    # process 0 writes from a host copy of the state; handing its outputs on is the barrier at the end
    host = distributed.to_host(state)
    outputs = [stage.finish(m.section, m.record, form.view(host, i), m.dir, step)
               if writer and i not in diverged else None for i, m in enumerate(members)]
    return Outcome(state, step, last, compile_s or 0.0, diverged, distributed.from_process0(outputs))


def train(stage: str, cfg, run_dir, *, resume: bool = False, max_steps: int | None = None, progress: bool = True,
          eval_fn: Callable | None = None) -> dict:
    """One run of `stage` ("stage1" | "acc" | "vae", mwmjax.train.stages.STAGES) of the run config
    `cfg` (a RunConfig, a YAML path or a mapping) in `run_dir`, to its section's step count (at
    most `max_steps` in all). eval_fn(world model, step) -> a JSON value, every log.eval_every
    steps, into metrics.jsonl. Returns {"step", "last": last metrics, "model": path, "state",
    "compile_s"} and whatever else the stage writes (the VAE's held-out "eval")."""
    entry = STAGES[stage]
    cfg = load_config(cfg)
    if not resume and (Path(run_dir) / checkpoint.FILENAME).exists():  # a fresh start would overwrite that run
        raise MWMError(f"{run_dir} already holds a training checkpoint ({checkpoint.FILENAME}): continue that run "
                       "with --resume, or train into another --out (nothing in it was changed)")
    st = entry.build(cfg).capped(max_steps)
    member = Member("", cfg.seed, Path(run_dir), getattr(cfg, entry.section), config.to_dict(cfg))
    out = drive(st, [member], Solo(st, member, _mesh(st.devices)), cfg.log, cfg.data.num_workers, resume=resume,
                progress=progress, eval_fn=eval_fn)
    return {"step": out.step, "last": out.last[0], **out.outputs[0], "state": out.state, "compile_s": out.compile_s}
