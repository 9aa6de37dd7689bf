"""AdamW, gradient clipping, learning-rate schedules and parameter EMA as pure functions.

The optimiser works on **whatever pytree it is given**: every leaf of `params` is trained and
gets Adam moments. To train only part of a model (LoRA-only post-training), pass only the
trainable sub-tree — `select(params, mask)` cuts it out, `merge(params, sub)` puts the updated
sub-tree back — so frozen leaves get no update and no optimiser state, and the clipping norm is
taken over the trainable gradients only, exactly as `clip_grad_norm_(lora_params)` in torch.

Semantics are torch's (`torch.optim.AdamW` single-tensor path after
`torch.nn.utils.clip_grad_norm_`):

    g      <- g * min(1, max_norm / (‖g‖₂ + 1e-6))          (global norm over all leaves)
    p      <- p * (1 - lr·wd)                                (decoupled decay, before the step)
    m      <- m + (1 - β1)·(g - m)                           (torch's lerp)
    v      <- β2·v + (1 - β2)·g²
    p      <- p - (lr / (1 - β1^t)) · m / (√v / √(1 - β2^t) + eps)

`t` is the step count after incrementing (1 on the first update). Moments are float32; a bf16
parameter is updated in float32 and cast back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


@dataclass(frozen=True)
class AdamWConfig:
    """torch.optim.AdamW hyper-parameters; `clip_norm` None disables gradient clipping."""

    lr: float
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01
    clip_norm: float | None = None


class AdamWState(NamedTuple):
    """step: () int32, updates applied so far; mu, nu: float32 pytrees shaped like params."""

    step: jax.Array
    mu: PyTree
    nu: PyTree


# ---------------------------------------------------------------------------- clipping
def global_norm(tree: PyTree) -> jax.Array:
    """L2 norm over every leaf, as clip_grad_norm_: the norm of the per-leaf norms. () float32."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    norms = jnp.stack([jnp.linalg.norm(jnp.ravel(x).astype(jnp.float32)) for x in leaves])
    return jnp.linalg.norm(norms)


def clip_by_global_norm(tree: PyTree, max_norm: float | jax.Array) -> tuple[PyTree, jax.Array]:
    """torch.nn.utils.clip_grad_norm_: scale every leaf by min(1, max_norm / (norm + 1e-6)).

    Returns (clipped tree, pre-clip global norm). Like torch, the scale is always applied
    (it is exactly 1.0 when the norm is below max_norm)."""
    norm = global_norm(tree)
    coef = jnp.minimum(max_norm / (norm + 1e-6), 1.0)
    clipped = jax.tree_util.tree_map(lambda g: (g.astype(jnp.float32) * coef).astype(g.dtype), tree)
    return clipped, norm


# ---------------------------------------------------------------------------- AdamW
def adamw_init(params: PyTree) -> AdamWState:
    """Zero moments shaped like `params` (float32) and step 0."""
    zeros = lambda p: jnp.zeros(jnp.shape(p), jnp.float32)
    return AdamWState(
        step=jnp.zeros((), jnp.int32),
        mu=jax.tree_util.tree_map(zeros, params),
        nu=jax.tree_util.tree_map(zeros, params),
    )


def adamw_update(
    grads: PyTree,
    state: AdamWState,
    params: PyTree,
    cfg: AdamWConfig,
    lr: float | jax.Array | None = None,
    weight_decay: float | jax.Array | None = None,
    clip_norm: float | jax.Array | None = None,
) -> tuple[PyTree, AdamWState, dict]:
    """One AdamW step. grads/params: the same pytree; `lr` (may be traced, e.g. from a schedule)
    overrides cfg.lr, `weight_decay` and `clip_norm` (may be traced: a sweep's per-run values)
    override cfg's; whether to clip at all stays cfg.clip_norm's choice (None: never).
    jit with `cfg` static: jax.jit(adamw_update, static_argnums=3).

    Returns (new_params, new_state, stats) with stats = {"grad_norm": pre-clip global norm,
    "clip_coef": the scale applied (1 without clipping), "lr": the learning rate used}."""
    lr = jnp.asarray(cfg.lr if lr is None else lr, jnp.float32)
    weight_decay = cfg.weight_decay if weight_decay is None else weight_decay
    grad_norm = global_norm(grads)
    if cfg.clip_norm is not None:
        clip_coef = jnp.minimum((cfg.clip_norm if clip_norm is None else clip_norm) / (grad_norm + 1e-6), 1.0)
    else:
        clip_coef = jnp.ones((), jnp.float32)

    step = state.step + 1
    t = step.astype(jnp.float32)
    b1, b2 = cfg.b1, cfg.b2
    # 1 - β^t as -expm1(t·log β) with log β from the float64 host value: computing β^t in float32
    # loses ~1e-5 relative for β2 = 0.999 (0.999 is not exact in float32), torch uses float64.
    one_minus_pow = lambda b: -jnp.expm1(t * math.log(b)) if b > 0 else jnp.ones((), jnp.float32)
    step_size = lr / one_minus_pow(b1)
    bc2_sqrt = jnp.sqrt(one_minus_pow(b2))
    decay = 1.0 - lr * weight_decay

    def leaf(p, g, m, v):
        g = g.astype(jnp.float32)
        if cfg.clip_norm is not None:
            g = g * clip_coef
        m = m + (1.0 - b1) * (g - m)
        v = v * b2 + (1.0 - b2) * g * g
        # Under jit XLA may fuse p·decay and the subtraction into one FMA (torch rounds p·decay
        # first): at most 1 ulp of p per step apart; eager execution rounds as torch does.
        p32 = p.astype(jnp.float32) * decay
        p32 = p32 - step_size * (m / (jnp.sqrt(v) / bc2_sqrt + cfg.eps))
        return p32.astype(p.dtype), m, v

    treedef = jax.tree_util.tree_structure(params)
    out = [
        leaf(p, g, m, v)
        for p, g, m, v in zip(
            treedef.flatten_up_to(params),
            treedef.flatten_up_to(grads),
            treedef.flatten_up_to(state.mu),
            treedef.flatten_up_to(state.nu),
        )
    ]
    new_params = treedef.unflatten([o[0] for o in out])
    new_state = AdamWState(
        step=step,
        mu=treedef.unflatten([o[1] for o in out]),
        nu=treedef.unflatten([o[2] for o in out]),
    )
    return new_params, new_state, {"grad_norm": grad_norm, "clip_coef": clip_coef, "lr": lr}


# ---------------------------------------------------------------------------- sub-trees
def select(params: dict, mask: dict | None) -> dict:
    """The sub-tree of a nested-dict `params` whose `mask` leaves are True (None: everything).

    `mask` mirrors `params` (a bool per leaf, or a bool for a whole sub-dict); dicts left empty
    are dropped, so the result holds only trainable arrays."""
    if mask is None:
        return params
    if isinstance(mask, bool):
        return params if mask else {}
    out = {}
    for k, v in params.items():
        m = mask.get(k, False)
        if isinstance(v, dict):
            sub = select(v, m)
            if sub:
                out[k] = sub
        elif not isinstance(m, dict) and bool(m):
            out[k] = v
    return out


def merge(params: dict, sub: dict) -> dict:
    """`params` with the leaves of the sub-tree `sub` (as from `select`) replacing theirs."""
    out = dict(params)
    for k, v in sub.items():
        out[k] = merge(params[k], v) if isinstance(v, dict) and isinstance(params.get(k), dict) else v
    return out


# ---------------------------------------------------------------------------- schedules
# `step` is the number of updates already applied (state.step before the update: 0 for the
# first); the shapes follow transformers' get_*_schedule_with_warmup (lr 0 at step 0 when
# warmup > 0). All return () float32 and accept a traced step.
def constant(step, base_lr: float) -> jax.Array:
    """base_lr at every step."""
    del step
    return jnp.full((), base_lr, jnp.float32)


def warmup_constant(step, base_lr: float, warmup: int) -> jax.Array:
    """Linear warm-up base_lr·step/warmup for step < warmup, then base_lr."""
    s = jnp.asarray(step, jnp.float32)
    frac = jnp.minimum(s / max(warmup, 1), 1.0) if warmup > 0 else jnp.ones((), jnp.float32)
    return base_lr * frac


def warmup_cosine(step, base_lr: float, warmup: int, total: int, final_lr: float = 0.0) -> jax.Array:
    """Linear warm-up to base_lr over `warmup` steps, then half a cosine from base_lr at step
    `warmup` down to final_lr at step `total` (and final_lr after)."""
    s = jnp.asarray(step, jnp.float32)
    warm = base_lr * s / max(warmup, 1)
    progress = jnp.clip((s - warmup) / max(total - warmup, 1), 0.0, 1.0)
    cos = final_lr + (base_lr - final_lr) * 0.5 * (1.0 + jnp.cos(math.pi * progress))
    return jnp.where(s < warmup, warm, cos).astype(jnp.float32)


# ---------------------------------------------------------------------------- EMA
def ema_update(ema: PyTree, params: PyTree, decay: float | jax.Array) -> PyTree:
    """DiT's update_ema: ema <- decay·ema + (1 - decay)·params, leaf by leaf (NWM: 0.9999)."""
    return jax.tree_util.tree_map(
        lambda e, p: (e * decay + p.astype(e.dtype) * (1.0 - decay)).astype(e.dtype), ema, params
    )
