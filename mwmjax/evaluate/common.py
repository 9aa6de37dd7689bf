"""What the evaluation programs share: sample selection and batching, timing, summaries and
Markdown tables."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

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


def batches(ds, builder, rows: np.ndarray, batch_size: int):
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
