"""Research sweeps as one compiled graph: K training runs stacked on a leading axis and advanced
together by one `jax.vmap`-ed, jitted step.

A sweep is a base run config, a grid of settings (the product of every `--grid KEY=V1,V2`) and
N seeds (the config's seed + 0..N−1). Run k of a sweep is **the same run** as `mwm train` with
its overrides: its own initial state from its seed, its own `BatchIterator` (the same data
order), the same per-step keys `fold_in(PRNGKey(seed), step)` and the same step function —
Stage I's `stage1.train_step` or ACC's `acc.acc_step`, which read their float settings
(`Stage1Hypers`, `ACCHypers`: learning rate, weight decay, clip norm, EMA decay, LoRA α/r) as
traced inputs. A solo run passes its own hypers unbatched; a sweep stacks them and vmaps the
step over the run axis, so its numbers equal the solo runs' to float tolerance (vmap may change
the order of float sums).

Settings that change shapes or the program (model width, LoRA rank, loss kind, context state,
the ACC truncation subset — a different schedule length —, whether to clip at all, the data, the
tokenizer, the step count) split the runs into groups: runs whose configs agree everywhere but in
the traced settings and the seed form one group, trained as one compiled step; groups run one
after another. `compiles` counts the step compilations actually made.

API:
    plan(base, grid, seeds) -> [SweepRun]        the runs, their names and overrides (grid: the
                                                  product of {key: [values]}, or a list of settings)
    group_runs(stage, runs) -> [[run index]]      the groups, one compiled step each
    stacked_step(update, setup) -> jitted f(states, batches, keys, hypers, shared)
    run_sweep(stage, base, grid, seeds, out, ...) -> the summary written to sweep.json
    seed_table(runs) -> final metrics per setting, mean ± 95 % t-interval over seeds
    stack / unstack                               K pytrees <-> one with a leading run axis

Outputs in `out`: `runs/<name>/metrics.jsonl` and `model.safetensors` (+ `adapter/` for ACC), as
`mwm train` writes them; `groups/<g>/checkpoint.safetensors`, the whole group's stacked state,
keys and every run's iterator position (atomic; `resume=True` continues it exactly); `sweep.json`
(`runs` with name, seed, overrides and final metrics, `groups`, `compiles`, `table`) and
`sweep.md`. With several processes (mwmjax.distributed) the ("runs", "data") mesh spans them:
each process builds only its block of every stacked batch (its runs, its rows of each), and
process 0 writes every output. The CLI is `mwm sweep stage1|acc --config CFG --grid KEY=V1,V2 --seeds N --out DIR`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import yaml

from mwmjax import config, distributed
from mwmjax.compilation import TraceCounter
from mwmjax.data import BatchIterator
from mwmjax.errors import MWMError
from mwmjax.files import write_json, write_text
from mwmjax.stats import mean_ci
from mwmjax.train import acc, checkpoint, guard, loop, parallel, stage1
from mwmjax.train.config import RunConfig, load_config
from mwmjax.train.sinks import read_jsonl

# stage -> (its Trainable builder, its traced settings)
STAGES = {"stage1": (loop.stage1_trainable, stage1.Stage1Hypers), "acc": (loop.acc_trainable, acc.ACCHypers)}
NOT_TABLED = ("step", "steps_per_s", "lr", "k", "skipped")  # bookkeeping, not results


@dataclasses.dataclass(frozen=True)
class SweepRun:
    name: str
    seed: int
    overrides: dict  # {dotted key: value} of the grid point (the seed apart)
    cfg: RunConfig


def _get(cfg, path: str):
    for k in path.split("."):
        cfg = getattr(cfg, k)
    return cfg


def _label(v) -> str:
    return json.dumps(v) if isinstance(v, (list, tuple, dict)) else str(v)


def points(grid: dict[str, list] | list[dict]) -> list[dict]:
    """The settings of a sweep: a grid {key: [values]} is the product of its values (in the order
    given); a list of {key: value} mappings is taken as it is (e.g. a set of named ablations)."""
    if isinstance(grid, dict):
        for key, values in grid.items():
            if not values:
                raise MWMError(f"grid key {key!r} has no values; write it as {key}=V1,V2,...")
        return [dict(zip(grid, p)) for p in itertools.product(*grid.values())]
    return [dict(p) for p in grid]


def plan(base: RunConfig, grid: dict[str, list] | list[dict], seeds: int) -> list[SweepRun]:
    """Every point of the grid (`points`) × seeds base.seed + 0..seeds−1. Values are Python
    values or YAML scalars as text ("3e-4"); each is converted to its field's type, and the run's
    overrides record the converted value."""
    if seeds < 1:
        raise MWMError(f"a sweep needs at least one seed, got --seeds {seeds}")
    runs = []
    for point in points(grid):
        cfg = base
        for key, v in point.items():
            cfg = config.with_value(cfg, key, yaml.safe_load(v) if isinstance(v, str) else v)
        overrides = {key: config.to_dict(_get(cfg, key)) for key in point}
        for s in range(seeds):
            seed = base.seed + s
            parts = [f"{k}={_label(v)}" for k, v in overrides.items()] + [f"seed={seed}"]
            name = "_".join(parts).replace("/", "-").replace(" ", "")
            runs.append(SweepRun(name, seed, overrides, config.with_value(cfg, "seed", seed)))
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise MWMError("the grid names two runs alike (a value given twice?); give each value once")
    return runs


def _program(stage: str, cfg: RunConfig) -> str:
    """What a compiled step depends on: the config without its seed and traced settings (whether
    clipping happens at all stays, as it changes the program)."""
    d = config.to_dict(cfg)
    del d["seed"]
    for path in STAGES[stage][1].PATHS.values():
        *head, leaf = path.split(".")
        node = d
        for k in head:
            node = node[k]
        if node[leaf] is not None:
            node[leaf] = "<traced>"
    return json.dumps(d, sort_keys=True)


def group_runs(stage: str, runs: list[SweepRun]) -> list[list[int]]:
    """Indices of the runs that share one compiled step, groups in order of first appearance."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(_program(stage, r.cfg), []).append(i)
    return list(groups.values())


def stack(trees: list) -> Any:
    """K pytrees of equal structure -> one with a leading run axis (K, ...) on every leaf."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree, k: int) -> Any:
    """Run k of a stacked pytree."""
    return jax.tree_util.tree_map(lambda a: a[k], tree)


def stacked_step(update, setup, donate: bool = True):
    """The per-run `update(state, batch, key, shared, setup, hypers)` vmapped over the run axis
    and jitted: f(states, batches, keys, hypers, shared) -> (states, metrics), every argument but
    `shared` (the frozen values every run reads) with a leading run axis."""
    def one(state, batch, key, hypers, shared):
        return update(state, batch, key, shared, setup, hypers)

    def step(states, batches, keys, hypers, shared):
        return jax.vmap(one, in_axes=(0, 0, 0, 0, None))(states, batches, keys, hypers, shared)

    return jax.jit(step, donate_argnums=(0,) if donate else ())


def _step_keys(keys, step: int):
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, step)


def _fingerprint(runs: list[SweepRun]) -> dict:
    """What a group checkpoint must match to be resumed: every run's config."""
    return {"runs": [config.to_dict(r.cfg) for r in runs]}


def _start(tr, runs: list[SweepRun], its: list, gdir: Path, tag: str, resume: bool):
    """-> (stacked state, stacked base keys (K, 2), step): the group's checkpoint (its iterators
    moved to their saved positions) when resuming and one exists, else each run's fresh state."""
    if resume and (gdir / checkpoint.FILENAME).exists():
        state, keys, step, it_states = checkpoint.load(
            gdir, stage=tag, config=_fingerprint(runs), check_keys=("runs",),
            complete=lambda saved: {"runs": [config.to_dict(load_config(c)) for c in saved.get("runs", [])]})
        for it, s in zip(its, it_states["runs"]):
            it.load_state_dict(s)
        return state, keys, step
    keys = [jax.random.PRNGKey(r.cfg.seed) for r in runs]
    return stack([tr.fresh(k) for k in keys]), stack(keys), 0


def _train_group(stage: str, runs: list[SweepRun], out: Path, gi: int, *, resume: bool, max_steps, devices,
                 progress: bool) -> dict[str, dict]:
    """Train one group's runs as one stacked state and write each run's outputs: the loop of
    `loop._drive` with K iterators, K keys and per-run metrics rows. A run whose step was not
    finite (under on_nonfinite "stop") freezes at its last finite state, gets a `diverged` row
    and no model. Returns {diverged run's name: {"step", "what"}}."""
    build, _ = STAGES[stage]
    cfg0 = runs[0].cfg  # the group's runs differ from it only in seed and traced settings
    tr = build(cfg0)
    run = tr.run if max_steps is None else dataclasses.replace(tr.run, total=min(tr.run.total, max_steps))
    gdir, tag, lg = out / "groups" / str(gi), f"sweep-{stage}", cfg0.log
    dirs = [out / "runs" / r.name for r in runs]
    writer, who = distributed.is_writer(), distributed.tag()
    for d in dirs if writer else ():
        d.mkdir(parents=True, exist_ok=True)
    mesh = parallel.runs_mesh(devices, len(runs), run.batch_size)
    # this process's block of every stacked batch: its runs, and its rows of each
    mine, rows = ((slice(None), None) if mesh is None else
                  parallel.local_block(parallel.runs_sharding(mesh, batch=True), (len(runs), run.batch_size)))
    local = range(len(runs))[mine]
    its = [BatchIterator(run.dataset, run.builder, run.batch_size, seed=r.cfg.seed, num_workers=cfg0.data.num_workers,
                         rows=rows) for r in runs]
    emit = [loop.MetricsLog(d, lg.tensorboard) for d in dirs]
    skip = getattr(cfg0, loop.SECTIONS[stage]).on_nonfinite == "skip"
    diverged: dict[int, dict] = {}
    try:
        with loop.stop_requests() as signals:
            state, keys, step = _start(tr, runs, its, gdir, tag, resume)
            hypers, shared = stack([tr.hypers_of(r.cfg) for r in runs]), tr.shared
            if mesh is None:
                place = place_batch = jax.device_put
            else:
                place = lambda tree: parallel.shard_runs(tree, mesh)
                place_batch = lambda tree: parallel.shard_local(tree, parallel.runs_sharding(mesh, batch=True),
                                                                (len(runs), run.batch_size))
                shared = parallel.put_tree(shared, parallel.param_shardings(shared, mesh))
            state, keys, hypers = place(state), place(keys), place(hypers)
            fn = stacked_step(tr.update, tr.setup)
            bar = loop.progress_bar(run.total, step, f"sweep {stage} group {gi}", progress and writer)
            t0, n0 = time.perf_counter(), step

            def mark(record):  # runs whose guard stopped them (mwmjax.train.guard): frozen, reported once
                for i in np.flatnonzero(np.asarray(record["first"]) >= 0) if not skip else ():
                    if i not in diverged:
                        diverged[i] = {"step": int(record["first"][i]), "what": guard.describe(record["what"][i])}
                        emit[i]({"step": step, "diverged": diverged[i]})
                        bar.write(f"{who}sweep {stage}: run {runs[i].name} diverged: its {diverged[i]['what']} became "
                                  f"non-finite at step {diverged[i]['step']}; it stays frozen there, the others go on")

            while step < run.total and len(diverged) < len(runs):
                hbs = [run.prepare(next(it)) if i in local else it.skip() for i, it in enumerate(its)]
                batch = {k: np.stack([hbs[i][k] for i in local]) for k in hbs[local[0]] if k not in ("traj", "t")}
                batch = place_batch(batch)
                state, m = fn(state, batch, place(_step_keys(keys, step)), hypers, shared)
                step += 1
                logs = step % lg.every == 0 or step == run.total
                grid = lg.sample_every and (step % lg.sample_every == 0 or step == run.total)
                if logs or grid:  # the device is read here anyway
                    record = distributed.to_host(state["guard"])
                    mark(record)
                live = [i for i in range(len(runs)) if i not in diverged]
                if logs:
                    m = distributed.to_host(m)
                    rate = (step - n0) / max(time.perf_counter() - t0, 1e-9)  # steps of the group (and of each run)
                    for i in live:
                        skipped = {"skipped": int(record["skipped"][i])} if skip else {}
                        emit[i]({"step": step, **{n: float(v[i]) for n, v in m.items()}, **skipped, "steps_per_s": rate})
                    if live:
                        bar.set_postfix(loss=f"{float(np.mean(m['loss'][live])):.4f}", it_s=f"{rate:.2f}")
                bar.update(1)
                if grid:
                    gs, gb = loop.grid_inputs(state, None, batch, lead=1)
                    for i in live if writer else ():
                        hb = hbs[i] if gb is None else unstack(gb, i)
                        loop.write_grid(dirs[i] / "samples" / f"step_{step:06d}.png", run.grid(unstack(gs, i), hb, step),
                                        f"{stage} | {runs[i].name} | step {step}", run.caption)
                stop = distributed.any_process(signals)  # a signal up to here stops after this step, every process alike
                if step % lg.ckpt_every == 0 or step == run.total or stop or len(diverged) == len(runs):
                    if not (logs or grid):
                        mark(distributed.to_host(state["guard"]))
                    checkpoint.save(gdir, stage=tag, step=step, state=state, key=keys,
                                    iterator_state={"runs": [it.state_dict() for it in its]}, config=_fingerprint(runs))
                if stop and step < run.total:
                    bar.close()
                    by = signals[0] if signals else "a signal to another process"
                    raise MWMError(f"sweep group {gi} stopped by {by} after step {step} of {run.total}; its "
                                   f"checkpoint in {gdir} holds it: continue with `mwm sweep ... --resume` (bit for bit)")
            mark(distributed.to_host(state["guard"]))  # a resumed group may have nothing left to run
            bar.close()
    finally:
        for closable in its + emit:
            closable.close()
    host = distributed.to_host(state)
    for i, (r, d) in enumerate(zip(runs, dirs)):
        if i not in diverged and writer:
            tr.finish(r.cfg, unstack(host, i), d, step)
    distributed.barrier(f"sweep group {gi} written")
    return {runs[i].name: v for i, v in diverged.items()}


def _final(run_dir: Path, required: bool = True) -> dict | None:
    """The last metrics row of a run (None for none when not `required`: a run that diverged
    before its first row)."""
    path = run_dir / "metrics.jsonl"
    rows = [r for r in (read_jsonl(path) if path.exists() else []) if "loss" in r]
    if not rows:
        if not required:
            return None
        raise MWMError(f"{path} holds no metrics; the run did not train (rerun the sweep without --resume)")
    return rows[-1]


def seed_table(runs: list[dict], level: float = 0.95) -> list[dict]:
    """Final metrics per setting (runs with equal overrides, i.e. differing only by seed): for
    each metric the mean over seeds and its `level` t-interval (mean ± t·sd/√n; None for one
    seed). runs: sweep.json's run entries ({"overrides", "final"}, "diverged" for a run that
    did not finish: left out of the statistics, its seed listed under "diverged")."""
    settings: dict[str, list[dict]] = {}
    for r in runs:
        settings.setdefault(json.dumps(r["overrides"], sort_keys=True), []).append(r)
    table = []
    for everyone in settings.values():
        members = [r for r in everyone if "diverged" not in r]
        n = len(members)
        metrics = {}
        for name in (m for m in (members[0]["final"] if members else {}) if m not in NOT_TABLED):
            v = [float(r["final"][name]) for r in members]
            m = mean_ci(v, level)
            metrics[name] = {"mean": m["mean"], "ci95": m["ci95"], "values": v}
        table.append({"overrides": everyone[0]["overrides"], "n": n, "seeds": [r["seed"] for r in members],
                      "diverged": [r["seed"] for r in everyone if "diverged" in r], "metrics": metrics})
    return table


def sweep_markdown(summary: dict) -> str:
    from mwmjax.evaluate.common import markdown_table

    table = summary["table"]
    metrics = list(dict.fromkeys(m for t in table for m in t["metrics"]))  # a setting whose runs all diverged has none
    keys = list(dict.fromkeys(k for t in table for k in t["overrides"]))  # a list of settings may vary its keys

    def cell(e):
        if e is None or e["mean"] is None:
            return "—"
        if e["ci95"] is None:
            return f"{e['mean']:.5g}"
        return f"{e['mean']:.5g} ± {(e['ci95'][1] - e['ci95'][0]) / 2:.2g}"

    setting = lambda t: [_label(t["overrides"][k]) if k in t["overrides"] else "(base)" for k in keys]  # noqa: E731
    any_diverged = any(t.get("diverged") for t in table)  # the column only when a run diverged
    rows = [setting(t) + [t["n"]] + ([", ".join(map(str, t["diverged"])) or "—"] if any_diverged else [])
            + [cell(t["metrics"].get(m)) for m in metrics] for t in table]
    note = (" A run whose step became non-finite (NaN or Inf) is frozen there, left out and listed by seed under "
            "`diverged`." if any_diverged else "")
    return (f"# Sweep — {summary['stage']}, {len(summary['runs'])} runs, {len(summary['groups'])} groups, "
            f"{summary['compiles']} step compilations\n\nFinal metrics per setting: mean ± half-width of the 95 % "
            f"t-interval over the seeds that finished.{note}\n\n"
            + markdown_table(keys + ["seeds"] + (["diverged"] if any_diverged else []) + metrics, rows))


def run_sweep(stage: str, base, grid: dict[str, list] | list[dict], seeds: int, out, *, resume: bool = False,
              max_steps: int | None = None, devices: int | None = None, progress: bool = True) -> dict:
    """Train every run of the sweep (see the module doc) and write its outputs into `out`.

    base: a RunConfig, YAML path or mapping; grid: {dotted key: [values]} (their product) or a
    list of {dotted key: value} settings (`points`); devices: the mesh
    size (None: the config's train.devices / acc.devices; 0: all). Returns the sweep.json summary."""
    if stage not in STAGES:
        raise MWMError(f"mwm sweep trains {' or '.join(STAGES)}, not {stage!r}")
    base = load_config(base)
    if stage == "stage1" and base.train.fsdp:
        raise MWMError("a sweep shards whole runs over devices, not parameters: set train.fsdp=false")
    out = Path(out)
    if not resume and ((out / "groups").exists() or (out / "sweep.json").exists()):
        raise MWMError(f"{out} already holds a sweep: pass --resume to continue it, or choose another --out")
    runs = plan(base, grid, seeds)
    groups = group_runs(stage, runs)
    if devices is None:
        devices = base.train.devices if stage == "stage1" else base.acc.devices
    diverged: dict[str, dict] = {}
    with TraceCounter() as traces:  # of the stacked step (`stacked_step`): one per compilation
        for gi, members in enumerate(groups):
            diverged |= _train_group(stage, [runs[i] for i in members], out, gi, resume=resume, max_steps=max_steps,
                                     devices=devices, progress=progress)

    def entry(r: SweepRun, gi: int) -> dict:
        run_dir = out / "runs" / r.name
        if r.name in diverged:
            return {"name": r.name, "seed": r.seed, "overrides": r.overrides, "group": gi,
                    "final": _final(run_dir, required=False), "model": None, "diverged": diverged[r.name]}
        return {"name": r.name, "seed": r.seed, "overrides": r.overrides, "group": gi, "final": _final(run_dir),
                "model": str(run_dir / "model.safetensors")}

    if not distributed.is_writer():  # the summary reads the metrics process 0 wrote
        return distributed.from_process0(None)
    entries = [entry(runs[i], gi) for gi, members in enumerate(groups) for i in members]
    entries.sort(key=lambda e: [r.name for r in runs].index(e["name"]))
    summary = {"stage": stage, "grid": {k: list(v) for k, v in grid.items()} if isinstance(grid, dict) else points(grid),
               "seeds": [base.seed + s for s in range(seeds)], "base_config": config.to_dict(base),
               "runs": entries, "groups": [{"runs": [runs[i].name for i in members]} for members in groups],
               "compiles": traces["step"], "table": seed_table(entries)}
    write_json(out / "sweep.json", summary)
    write_text(out / "sweep.md", sweep_markdown(summary))
    return distributed.from_process0(summary)
