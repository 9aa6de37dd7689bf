"""Stage I: teacher-forced diffusion pretraining of the CDiT, one jitted step.

The step reads its float settings as traced values (`Stage1Config.hypers()`, a
`mwmjax.train.stage.Hypers`), so one compiled step serves any learning rate, weight decay, clip norm or EMA
decay, and `mwmjax.train.sweep` runs K of them as the same step under `jax.vmap`.

Batch layout as NWM: each observation carries `ctx` context frames and G goals; the goals are
flattened into the batch, each paired with its observation's context.
    obs: (B, ctx, H, W, 3) images in [-1, 1] (or "obs_latents" (B, ctx, h, w, c))
    goals: (B, G, H, W, 3) (or "goal_latents" (B, G, h, w, c)) · actions: (B, G, 3) · rel_t: (B, G)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from mwmjax import cdit, optim
from mwmjax import diffusion as D
from mwmjax.tokenizer import TokenizerConfig, tokenizer_encode
from mwmjax.train import guard
from mwmjax.train.stage import Hypers

LR_SCHEDULES = ("constant", "warmup_constant", "warmup_cosine")


@dataclasses.dataclass(frozen=True)
class Stage1Config:
    """Stage I (the `train:` section of a run config). NWM: lr 6e-5, batch 12 observations with
    4 goals each, AdamW without weight decay, EMA 0.9999."""

    batch_size: int = 12  # observations per step (each with data.goals_per_obs goals)
    steps: int = 100_000  # optimiser steps (also the horizon of warmup_cosine)
    lr: float = 6e-5
    weight_decay: float = 0.0
    clip_norm: float | None = 10.0
    warmup: int = 0
    lr_schedule: str = "constant"  # one of LR_SCHEDULES
    ema_decay: float = 0.9999
    num_diffusion_steps: int = 1000
    devices: int = 1  # data-parallel devices (0: all)
    fsdp: bool = False  # also shard parameters and optimiser moments over the devices
    on_nonfinite: str = "stop"  # a non-finite step: "stop" the run | "skip" the update (mwmjax.train.guard)

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        guard.check_mode(self.on_nonfinite, "train")

    @property
    def adamw(self) -> optim.AdamWConfig:
        return optim.AdamWConfig(lr=self.lr, weight_decay=self.weight_decay, clip_norm=self.clip_norm)

    def hypers(self) -> Hypers:
        """The settings the step reads as traced values: lr, weight decay, clip norm, EMA decay."""
        return Hypers.of(self, ema_decay=self.ema_decay)


def learning_rate(cfg, step, base_lr=None):
    """The schedule named by cfg.lr_schedule at `step` (updates applied so far), scaling base_lr
    (cfg.lr unless given; may be traced)."""
    lr = cfg.lr if base_lr is None else base_lr
    if cfg.lr_schedule == "constant":
        return optim.constant(step, lr)
    if cfg.lr_schedule == "warmup_constant":
        return optim.warmup_constant(step, lr, cfg.warmup)
    if cfg.lr_schedule == "warmup_cosine":
        return optim.warmup_cosine(step, lr, cfg.warmup, cfg.steps)
    raise ValueError(f"unknown lr_schedule {cfg.lr_schedule!r}")


def init_state(params: dict) -> dict:
    """Training state: params, their EMA, AdamW moments. (The step count lives in opt.step.)"""
    return {"params": params, "ema": jax.tree_util.tree_map(jnp.array, params), "opt": optim.adamw_init(params),
            "guard": guard.init()}


def encode_batch(batch: dict, tok_params, tok_cfg: TokenizerConfig, key=None) -> tuple[jax.Array, jax.Array]:
    """-> (context latents (B, ctx, h, w, c), goal latents (B, G, h, w, c))."""
    def enc(images):
        b, n = images.shape[:2]
        z = tokenizer_encode(tok_params, tok_cfg, images.reshape((b * n,) + images.shape[2:]), key)
        return z.reshape((b, n) + z.shape[1:])

    ctx = batch["obs_latents"] if "obs_latents" in batch else enc(batch["obs"])
    goals = batch["goal_latents"] if "goal_latents" in batch else enc(batch["goals"])
    return ctx, goals


def flatten_goals(ctx, goals, actions, rel_t):
    """Pair every goal with its observation's context: leading (B, G) -> (B·G)."""
    b, g = goals.shape[:2]
    x_cond = jnp.repeat(ctx, g, axis=0)
    return x_cond, goals.reshape((b * g,) + goals.shape[2:]), actions.reshape(b * g, 3), rel_t.reshape(b * g)


def loss_fn(params, model_cfg: cdit.CDiTConfig, schedule: D.Schedule, x_cond, x_start, y, rel_t, key):
    """Mean Stage I loss over the flattened batch and its per-term metrics."""
    kt, kn = jax.random.split(key)
    n = x_start.shape[0]
    i = jax.random.randint(kt, (n,), 0, schedule.num_steps)
    noise = jax.random.normal(kn, x_start.shape, x_start.dtype)
    fn = lambda x, t: cdit.apply(params, model_cfg, x, t, y, x_cond, rel_t)
    terms = D.training_losses(fn, schedule, x_start, i, noise)
    return jnp.mean(terms["loss"]), {"mse": jnp.mean(terms["mse"]), "vb": jnp.mean(terms["vb"])}


@dataclasses.dataclass(frozen=True)
class Stage1Setup:
    """The static configs a compiled Stage I step is specialised on."""

    model: cdit.CDiTConfig
    tokenizer: TokenizerConfig
    train: Stage1Config


def train_step(state: dict, batch: dict, key: jax.Array, tok_params: Any, setup: Stage1Setup,
               hypers: Hypers | None = None) -> tuple[dict, dict]:
    """One Stage I update (jit it with `setup` static: `make_train_step`). hypers: the float
    settings (None: `setup.train.hypers()`, folded in as constants)."""
    train_cfg = setup.train
    h = train_cfg.hypers() if hypers is None else hypers
    schedule = D.make_schedule(None, train_cfg.num_diffusion_steps)
    kenc, kloss = jax.random.split(key)
    # images go through the VAE as a posterior draw, as the reference's `latent_dist.sample()`
    ctx, goals = encode_batch(batch, tok_params, setup.tokenizer, kenc)
    x_cond, x_start, y, rel_t = flatten_goals(ctx, goals, batch["actions"], batch["rel_t"])
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state["params"], setup.model, schedule, x_cond, x_start, y, rel_t, kloss
    )
    lr = learning_rate(train_cfg, state["opt"].step, h.lr)
    params, opt, stats = optim.adamw_update(grads, state["opt"], state["params"], train_cfg.adamw, lr=lr,
                                            weight_decay=h.weight_decay, clip_norm=h.clip_norm)
    ema = optim.ema_update(state["ema"], params, h.ema_decay)
    metrics = {"loss": loss, **aux, "grad_norm": stats["grad_norm"], "lr": stats["lr"]}
    new = {"params": params, "ema": ema, "opt": opt}
    return guard.apply(state, new, loss, stats["grad_norm"], params, train_cfg.on_nonfinite), metrics


def make_train_step(setup: Stage1Setup, donate: bool = True):
    """jit(train_step) with `setup` bound: f(state, batch, key, tok_params, hypers=None) -> (state, metrics)."""
    def step(state, batch, key, tok_params, hypers=None):
        return train_step(state, batch, key, tok_params, setup, hypers)
    return jax.jit(step, donate_argnums=(0,) if donate else ())
