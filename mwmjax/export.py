"""Portable compiled programs: the CEM planner, a rollout, a training step, exported with
`jax.export` for any of the platforms cpu, cuda and tpu from any host, and run where they land
with `jax.export.deserialize` alone (no mwmjax installed there).

An exported planner or rollout holds the world model's and the scorer's weights as constants, so
the file is the whole program: a robot reads it, deserializes it and calls it on images. The
code paths that differ by platform (attention, low-precision convolutions: `mwmjax.nn`) are
chosen per platform when the program is lowered (`lax.platform_dependent`), so one file carries
the right path for each platform it was exported for. The one exception is cuDNN's fused
attention: it can be traced only where cuDNN is present, so a program exported on a host without
a CUDA GPU carries XLA's portable attention for cuda; on a CUDA host it carries the fused kernel
for bf16/f16 models. `info["cuda_attention"]` says which.

    plan_program(wm, cfg, scorer) -> fn(context, goal, keys) -> dict   the planner on images
    rollout_program(wm, rel_t, sampler) -> fn(context, actions, keys)  predicted frames
    export_program(fn, args, platforms) -> jax.export.Exported
    save(path, exported, info) / load(path)                            PATH (bytes), its .json beside it (info)

Shapes (E episodes, ctx context frames, H×W images in [−1, 1], L plan steps, T rollout steps):
    context (E, ctx, H, W, 3) float32 · goal (E, H, W, 3) float32 · keys (E, 2) uint32 raw keys
    (`jax.random.split(jax.random.PRNGKey(seed), E)`) · actions (E, T, 3) float32, one model step each.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from mwmjax import nn, optim
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.files import write_bytes, write_json
from mwmjax.model import WorldModel
from mwmjax.planning.cem import CEMConfig, cem_core, initial_distribution
from mwmjax.planning.rollout import rollout
from mwmjax.planning.scorers import as_scorer

PLATFORMS = ("cpu", "cuda", "tpu")
PLAN_OUTPUTS = ("deltas", "positions", "yaw", "score", "best_score", "history_best")

# A training step's state holds optimiser moments: their type must have a name in a serialized program
# (a host that deserializes such a step registers the same namedtuple under the same name).
jax.export.register_namedtuple_serialization(optim.AdamWState, serialized_name="mwmjax.optim.AdamWState")


def plan_program(wm: WorldModel, cfg: CEMConfig, scorer):
    """The CEM planner on images: fn(context, goal, keys) -> {name: array} of `PLAN_OUTPUTS`
    (as `planning.cem.CEMResult`), equal to `cem_plan(wm, wm.encode(context), goal, keys, cfg, scorer)`."""
    scorer = as_scorer(scorer)
    cfg = dataclasses.replace(cfg, keep_latents=False)

    def plan(context, goal, keys):
        e = context.shape[0]
        mu, std = initial_distribution(wm, cfg, e)
        n = jnp.full((e,), cfg.len_traj, jnp.int32)
        r = cem_core(wm, wm.encode(context), goal, keys, mu, std, n, scorer, cfg.static(), "image")
        return {k: getattr(r, k) for k in PLAN_OUTPUTS}

    return plan


def rollout_program(wm: WorldModel, rel_t: float, sampler: SamplerConfig = SamplerConfig("ddim", 5)):
    """A rollout on images: fn(context, actions, keys) -> (E, T, H, W, 3) predicted frames in
    [−1, 1] (decoded, unclipped), as `planning.rollout.rollout` over `wm.encode(context)`. rel_t: the time a
    model step spans, in NWM's units (frames / 128)."""

    def roll(context, actions, keys):
        return wm.decode(rollout(wm, wm.encode(context), actions, rel_t, keys, sampler))

    return roll


def export_program(fn, args, platforms=PLATFORMS) -> jax.export.Exported:
    """`fn` exported for `platforms` at the shapes and dtypes of `args` (arrays or ShapeDtypeStructs)."""
    bad = [p for p in platforms if p not in PLATFORMS + ("rocm",)]
    if bad or not platforms:
        raise MWMError(f"export platforms must be among {PLATFORMS + ('rocm',)}, got {list(platforms)}")
    specs = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), args)
    return jax.export.export(jax.jit(fn), platforms=tuple(platforms))(*specs)


def describe(exported: jax.export.Exported, what: str, **extra) -> dict:
    """What an exported program is, for the file beside it: its platforms, input and output
    shapes, and which attention its cuda path holds."""
    shapes = lambda avals: [{"shape": list(a.shape), "dtype": str(a.dtype)} for a in avals]  # noqa: E731
    return {"program": what, "platforms": list(exported.platforms), "inputs": shapes(exported.in_avals),
            "outputs": shapes(exported.out_avals),
            "cuda_attention": ("cudnn (bf16/f16 models)" if nn.cudnn_attention_available() else "xla")
            if "cuda" in exported.platforms else None,
            "calling_convention_version": exported.calling_convention_version, "jax": jax.__version__, **extra}


def save(path, exported: jax.export.Exported, info: dict) -> Path:
    """The serialized program in `path` and `info` (with its sha256) beside it with the suffix .json,
    each atomically."""
    path = Path(path)
    data = bytes(exported.serialize())
    write_bytes(path, data)
    write_json(path.with_suffix(".json"), {**info, "sha256": hashlib.sha256(data).hexdigest(),
                                                      "bytes": len(data)})
    return path


def load(path) -> jax.export.Exported:
    """What a robot does, with only JAX installed: `jax.export.deserialize` of the file's bytes."""
    path = Path(path)
    if not path.is_file():
        raise MWMError(f"no exported program at {path}; write one with `mwm export plan --model M --out {path}`")
    return jax.export.deserialize(bytearray(path.read_bytes()))


def info_of(path) -> dict:
    """The description `save` wrote beside an exported program ({} when there is none)."""
    side = Path(path).with_suffix(".json")
    return json.loads(side.read_text()) if side.is_file() else {}
