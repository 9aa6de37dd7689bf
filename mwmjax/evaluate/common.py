"""What the evaluation programs share: sample selection and batching (split over the processes
of a run of several: `process_batches` or `process_share` with `batch_rows`, then `gather_parts`
or `gather_lists`), timing, summaries and Markdown tables."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from mwmjax import distributed
from mwmjax import lpips as L
from mwmjax.data.loader import stack_samples
from mwmjax.model import WorldModel


def summary(v) -> dict:
    a = np.asarray(v, np.float64).reshape(-1)
    if a.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def select_rows(rows: np.ndarray, max_samples: int | None) -> np.ndarray:
    """At most max_samples rows, evenly spread over the index (deterministic)."""
    if max_samples is None or max_samples >= len(rows):
        return rows
    pick = np.unique(np.linspace(0, len(rows) - 1, max_samples).round().astype(np.int64))
    return rows[pick]


def process_share(n: int, batch_size: int) -> range:
    """The indices of the batches this process evaluates, of the ceil(n / batch_size) batches of
    n samples: with several processes, each takes one contiguous run of them (process 0 the
    first), so `gather_parts` or `gather_lists` put the per-sample results back in the order one
    process makes them."""
    total = -(-n // batch_size)
    i, k = distributed.process_index(), distributed.process_count()
    return range(total * i // k, total * (i + 1) // k)


def batch_rows(n: int, batch_size: int, bi: int) -> tuple[np.ndarray, int]:
    """(indices (batch_size,) of batch bi's samples of n, padded by repeating its last, number of
    real samples): a short last batch keeps the shape of the others, so it runs the same program."""
    idx = np.arange(bi * batch_size, min((bi + 1) * batch_size, n))
    return np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])]), len(idx)


def process_batches(ds, builder, rows: np.ndarray, batch_size: int):
    """(batch index, batch dict of batch_size samples, real rows) of this process's batches
    (`process_share`) of the sample rows, padded as `batch_rows` pads (the last sample repeated,
    read once). A batch is the same batch whichever process evaluates it."""
    for bi in process_share(len(rows), batch_size):
        idx, real = batch_rows(len(rows), batch_size, bi)
        part = [builder.sample(ds, r) for r in rows[idx[:real]]]
        yield bi, stack_samples(part + [part[-1]] * (batch_size - real)), real


def gather_parts(part):
    """Every process's accumulated results (from its `process_batches`) as one process's, on
    every process (a collective). part: nested dicts (or tuples) whose leaves are per-sample lists (joined in
    process order), fixed-length lists of them (one per horizon: joined item by item) or other
    values (process 0's, or the first that is not None)."""
    def join(*xs):
        if isinstance(xs[0], dict):
            return {k: join(*(x[k] for x in xs)) for k in xs[0]}
        if isinstance(xs[0], tuple):
            return tuple(join(*items) for items in zip(*xs))
        if isinstance(xs[0], list):
            if xs[0] and all(isinstance(v, list) for v in xs[0]):
                return [join(*items) for items in zip(*xs)]
            return [v for x in xs for v in x]
        return next((x for x in xs if x is not None), None)

    return join(*distributed.gather(part))


def gather_lists(part: dict[str, list]) -> dict[str, list]:
    """Every process's lists (name -> what it appended over its `process_batches`, a value per
    sample or per batch, of any type) joined in process order: the lists one process makes, on
    every process (a collective)."""
    parts = distributed.gather(part)
    return {k: [v for p in parts for v in p[k]] for k in part}


def lpips_fn(lpips_params, lpips_cfg: L.LPIPSConfig):
    """jitted (a, b) -> (B,) LPIPS on [−1, 1] images."""
    f = jax.jit(lambda p, a, b: L.lpips(p, lpips_cfg, a, b))
    return lambda a, b: f(lpips_params, a, b)


def encode_jit(wm: WorldModel):
    return jax.jit(lambda w, x: w.encode(x))


def block(x):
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


def slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s.lower()).strip("_")


def timed(fn, *args, **kwargs):
    """(fn(*args, **kwargs) with every array ready, seconds it took)."""
    t0 = time.perf_counter()
    r = block(fn(*args, **kwargs))
    return r, time.perf_counter() - t0
