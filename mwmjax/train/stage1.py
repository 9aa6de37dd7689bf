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
from mwmjax.errors import MWMError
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
    # GameNGen's context-noise augmentation: each example's context latents get Gaussian noise of a
    # std drawn from U[0, context_noise_max], and the model is told the std (needs model.context_noise).
    # A model trained so learns to rely less on a context that is imperfect, as its own rollouts are. 0: off (NWM).
    context_noise_max: float = 0.0
    # EMA decay min(ema_decay, (1 + n) / (10 + n)) after n updates, so that a short run's EMA is not
    # dominated by the initial weights (with 0.9999, the initial weights keep e^-1 of the EMA after 10k steps).
    ema_warmup: bool = False

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        guard.check_mode(self.on_nonfinite, "train")
        if not self.context_noise_max >= 0:
            raise MWMError(f"train.context_noise_max must be >= 0, got {self.context_noise_max}")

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


def noise_context(key, x_cond, max_level: float):
    """x_cond (N, ctx, h, w, c) -> (x_cond + σ·ε, σ (N,)), one σ ~ U[0, max_level] per example."""
    ks, ke = jax.random.split(key)
    level = jax.random.uniform(ks, (x_cond.shape[0],), jnp.float32, 0.0, max_level)
    noisy = x_cond + level.reshape((-1,) + (1,) * (x_cond.ndim - 1)).astype(x_cond.dtype) * jax.random.normal(
        ke, x_cond.shape, x_cond.dtype)
    return noisy, level


def ema_decay_at(decay, updates, warmup: bool):
    """The EMA decay after `updates` optimiser updates: `decay`, or with warm-up min(decay, (1 + n) / (10 + n))."""
    if not warmup:
        return decay
    n = jnp.asarray(updates, jnp.float32)
    return jnp.minimum(decay, (1.0 + n) / (10.0 + n))


def loss_fn(params, model_cfg: cdit.CDiTConfig, schedule: D.Schedule, x_cond, x_start, y, rel_t, key, ctx_noise=None):
    """Mean Stage I loss over the flattened batch and its per-term metrics. ctx_noise: (N,) the std
    of the noise in x_cond (context-noise models only)."""
    kt, kn = jax.random.split(key)
    n = x_start.shape[0]
    i = jax.random.randint(kt, (n,), 0, schedule.num_steps)
    noise = jax.random.normal(kn, x_start.shape, x_start.dtype)
    fn = lambda x, t: cdit.apply(params, model_cfg, x, t, y, x_cond, rel_t, ctx_noise)
    terms = D.training_losses(fn, schedule, x_start, i, noise)
    return jnp.mean(terms["loss"]), {"mse": jnp.mean(terms["mse"]), "vb": jnp.mean(terms["vb"])}


@dataclasses.dataclass(frozen=True)
class Stage1Setup:
    """The static configs a compiled Stage I step is specialised on."""

    model: cdit.CDiTConfig
    tokenizer: TokenizerConfig
    train: Stage1Config

    def __post_init__(self):
        if self.train.context_noise_max > 0 and not self.model.context_noise:
            raise MWMError(f"train.context_noise_max={self.train.context_noise_max} needs a model that embeds the "
                           "noise level: set model.context_noise: true (or train.context_noise_max: 0)")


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
    level = None
    if train_cfg.context_noise_max > 0:  # a static choice: runs without it draw exactly the keys they always did
        kloss, knoise = jax.random.split(kloss)
        x_cond, level = noise_context(knoise, x_cond, train_cfg.context_noise_max)
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state["params"], setup.model, schedule, x_cond, x_start, y, rel_t, kloss, level
    )
    lr = learning_rate(train_cfg, state["opt"].step, h.lr)
    params, opt, stats = optim.adamw_update(grads, state["opt"], state["params"], train_cfg.adamw, lr=lr,
                                            weight_decay=h.weight_decay, clip_norm=h.clip_norm)
    ema = optim.ema_update(state["ema"], params, ema_decay_at(h.ema_decay, opt.step, train_cfg.ema_warmup))
    metrics = {"loss": loss, **aux, "grad_norm": stats["grad_norm"], "lr": stats["lr"]}
    new = {"params": params, "ema": ema, "opt": opt}
    return guard.apply(state, new, loss, stats["grad_norm"], params, train_cfg.on_nonfinite), metrics


def make_train_step(setup: Stage1Setup, donate: bool = True):
    """jit(train_step) with `setup` bound: f(state, batch, key, tok_params, hypers=None) -> (state, metrics)."""
    def step(state, batch, key, tok_params, hypers=None):
        return train_step(state, batch, key, tok_params, setup, hypers)
    return jax.jit(step, donate_argnums=(0,) if donate else ())
