"""The non-finite guard every training step runs under.

A step whose loss, gradient norm or updated parameters are not finite (NaN or ±Inf) is never
applied: the state after it is the state before it, selected inside the compiled step, so the
guard costs no host sync. What follows is the run's `on_nonfinite` setting (`MODES`):
  "stop" (default) — the run freezes at its last finite state and its driver stops it at the
      next point where it reads the device anyway (a metrics row, a sample grid, a checkpoint,
      the end), before anything is written: the last checkpoint and model stay as they were.
      In a sweep, only the diverged run freezes; the others go on.
  "skip" — the update is dropped, counted in `skipped` and training goes on (the learning-rate
      schedule does not advance on a dropped step: the optimiser's step count is state too).

The record travels in the state, `state["guard"]` (int32 scalars, stacked (K,) in a sweep), so
it is checkpointed, resumed and vmapped like the rest:
    steps    steps taken, applied or not (the driver's step count)
    skipped  steps not applied
    first    the first step (1-based) that was not finite, −1 while none was
    what     at that step, the bits of `QUANTITIES` that were not finite
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("stop", "skip")
QUANTITIES = {1: "loss", 2: "gradient norm", 4: "updated parameters"}


def check_mode(mode: str, section: str) -> None:
    if mode not in MODES:
        raise ValueError(f"{section}.on_nonfinite must be one of {MODES}, got {mode!r}")


def init() -> dict:
    # one array each: a state's leaves are donated to the compiled step, and a buffer only once
    return {"steps": jnp.zeros((), jnp.int32), "skipped": jnp.zeros((), jnp.int32),
            "first": jnp.full((), -1, jnp.int32), "what": jnp.zeros((), jnp.int32)}


def all_finite(tree) -> jax.Array:
    """() bool: every element of every leaf is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def apply(old: dict, new: dict, loss, grad_norm, updated, mode: str) -> dict:
    """The state after one guarded step.

    old: the state before the step (with its "guard"; a state without one starts a fresh
    record); new: the updated state, without "guard"; loss, grad_norm: () the step's values;
    updated: the tree of updated trainable values to check (the new parameters or adapters).
    Every leaf of `new` is taken where the step is finite (and, under "stop", no earlier step
    was not), else the leaf of `old`."""
    g = old.get("guard", init())
    what = ((~jnp.isfinite(loss)).astype(jnp.int32) + 2 * (~jnp.isfinite(grad_norm)).astype(jnp.int32)
            + 4 * (~all_finite(updated)).astype(jnp.int32))
    bad = what > 0
    frozen = g["first"] >= 0 if mode == "stop" else jnp.zeros((), bool)
    keep = ~bad & ~frozen
    # one conditional, not a select per leaf: selects predicated on the new values' finiteness
    # make XLA's CPU compiler several times slower on a training step (docs/benchmarks.md); under
    # vmap (a sweep) the conditional becomes those selects again
    body = jax.lax.cond(keep, lambda: new, lambda: {k: old[k] for k in new})
    steps = g["steps"] + 1
    first_bad = bad & (g["first"] < 0)
    guard = {"steps": steps, "skipped": g["skipped"] + (~keep).astype(jnp.int32),
             "first": jnp.where(first_bad, steps, g["first"]), "what": jnp.where(first_bad, what, g["what"])}
    return {**body, "guard": guard}


def describe(what: int) -> str:
    """The quantities named by `what`'s bits, e.g. "loss and gradient norm"."""
    names = [name for bit, name in QUANTITIES.items() if int(what) & bit]
    return ", ".join(names[:-1]) + " and " + names[-1] if len(names) > 1 else "".join(names) or "nothing"
