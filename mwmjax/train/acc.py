"""Stage II: ACC post-training with ICSD (docs/design.md §4), one jitted step.

Per training sample: ground-truth context latents, N future targets with their actions and
relative times. One truncation index k is drawn per step, uniformly over the training subset:
`subset="reference"` is MWM's code, timesteps {100, 200, …, 900}; `"inference"` the sampler's
own DDIM-`train_steps` timesteps ({0, 250, 500, 749, 999} for 5). For each future frame, in a
`lax.scan` carrying the rolling context:
  1. DDIM (η = 0) on the subset from Gaussian noise at its top step down to t_k, under
     stop-gradient, with the model in training mode (a fresh LoRA dropout mask per call, as torch
     draws one per forward);
  2. x̂0 at t_k *with gradient* (only the LoRA parameters are differentiated);
  3. ICSD: the state pushed into the context is what inference produces — DDIM-`train_steps`
     from the frame's start noise with the current adapters, no dropout, stop-gradient. The
     ablation's other states (paper Table VI): `context_state="x0"` pushes x̂0 itself, as MWM's
     released code does; `"renoised"` pushes x̂0 re-noised to the subset's next step down,
     q_sample(x̂0, t_{k−1}) with fresh noise, as MWM code's `p_sample_skip` (x̂0 itself at k = 0,
     where no step lies below).
Loss = mean over frames of LPIPS(decode(x̂0), target) with images in [−1, 1]; "l1" / "l2" compare
latents (the reference's mse term), "pixel_l1" / "pixel_l2" the decoded frames (the paper's
Table IV). With a VAE tokenizer the decoded frame is clipped to [−1, 1] first, as the reference
does (`lpips_clip`). k is traced: one compilation serves every k.

Batch: obs_latents (B, ctx, h, w, c) or obs (B, ctx, H, W, 3); targets (B, N, H, W, 3) images
or target_latents (B, N, h, w, c) (decoded through the tokenizer, as the reference does);
actions (B, N, 3); rel_t (B, N).

The step reads its float settings as traced values (`ACCConfig.hypers()`: learning rate, weight decay, clip
norm, the LoRA scale α/r), so one compiled step serves any of their values and
`mwmjax.train.sweep` vmaps it over runs. The truncation subset changes the schedule's length, so
it is a program choice (a sweep over it compiles one step per subset).

The step's inputs come in three bundles: `ACCSetup` (the static configs it is compiled for),
`Frozen` (the parameters it never changes) and `RolloutBatch` (one batch, latents and images).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from mwmjax import cdit, lora, optim
from mwmjax import diffusion as D
from mwmjax.lpips import LPIPSConfig, lpips
from mwmjax.tokenizer import TokenizerConfig, tokenizer_decode, tokenizer_encode
from mwmjax.train import guard
from mwmjax.train.stage import Hypers

CONTEXT_STATES = ("ic", "x0", "renoised")
LOSSES = ("lpips", "l1", "l2", "pixel_l1", "pixel_l2")
SUBSETS = ("reference", "inference")
LPIPS_CLIPS = ("vae", "always", "never")
REFERENCE_TIMESTEPS = tuple(range(100, 1000, 100))  # MWM's train_sf.py truncation subset


@dataclasses.dataclass(frozen=True)
class ACCConfig:
    """Stage II (the `acc:` section of a run config). Paper: 1.5k steps, lr 2e-4, batch 2, grad
    clip 10, LoRA r 64 α 16 dropout 0.1 on every adaLN modulation."""

    batch_size: int = 2
    steps: int = 1500
    lr: float = 2e-4
    weight_decay: float = 0.0
    clip_norm: float | None = 10.0
    train_steps: int = 5  # the inference sampler trained for: DDIM with this many steps (ICSD's state)
    subset: str = "reference"  # truncation subset: "reference" {100, …, 900} (MWM) | "inference" (DDIM-train_steps)
    context_state: str = "ic"  # "ic": ICSD's inference-consistent state; "x0": x̂0 (MWM's code); "renoised": q_sample(x̂0, t_{k−1})
    loss: str = "lpips"  # "lpips" / "pixel_l1" / "pixel_l2" on decoded frames; "l1" / "l2" on latents
    lpips_scale: str = "[-1,1]"  # "[0,255]" reproduces the MWM reference's decode scale (parity only)
    lpips_clip: str = "vae"  # clip the decoded frame before LPIPS: with a VAE tokenizer (the reference) | always | never
    lora: lora.LoRAConfig = lora.LoRAConfig()
    devices: int = 1  # data-parallel devices (0: all)
    on_nonfinite: str = "stop"  # a non-finite step: "stop" the run | "skip" the update (mwmjax.train.guard)

    def __post_init__(self):
        guard.check_mode(self.on_nonfinite, "acc")
        if self.context_state not in CONTEXT_STATES:
            raise ValueError(f"context_state must be one of {CONTEXT_STATES}, got {self.context_state!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.lpips_scale not in ("[-1,1]", "[0,255]"):
            raise ValueError(f"lpips_scale must be '[-1,1]' or '[0,255]', got {self.lpips_scale!r}")
        if self.subset not in SUBSETS:
            raise ValueError(f"subset must be one of {SUBSETS}, got {self.subset!r}")
        if self.lpips_clip not in LPIPS_CLIPS:
            raise ValueError(f"lpips_clip must be one of {LPIPS_CLIPS}, got {self.lpips_clip!r}")

    @property
    def adamw(self) -> optim.AdamWConfig:
        return optim.AdamWConfig(lr=self.lr, weight_decay=self.weight_decay, clip_norm=self.clip_norm)

    def hypers(self) -> Hypers:
        """The settings the step reads as traced values: lr, weight decay, clip norm, the LoRA scale α/r."""
        return Hypers.of(self, lora_scale=self.lora.scale)

    def schedule(self) -> D.Schedule:
        """The truncation subset's schedule (k indexes it)."""
        if self.subset == "reference":
            return D.schedule_from_steps(list(REFERENCE_TIMESTEPS))
        return self.inference_schedule()

    def inference_schedule(self) -> D.Schedule:
        """The sampler post-training targets (DDIM-train_steps): ICSD's state comes from it."""
        return D.make_schedule(str(self.train_steps))


@dataclasses.dataclass(frozen=True)
class ACCSetup:
    """The static configs a compiled ACC step is specialised on."""

    model: cdit.CDiTConfig
    tokenizer: TokenizerConfig
    acc: ACCConfig
    lpips: LPIPSConfig = LPIPSConfig()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frozen:
    """What ACC reads but never differentiates or changes: the backbone, the tokenizer and the
    LPIPS parameters (None when unused)."""

    params: dict
    tok_params: Any = None
    lpips: Any = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RolloutBatch:
    """One batch of self-rollout targets. ctx: (B, ctx, h, w, c) true context latents ·
    targets: (B, N, H, W, 3) images in [−1, 1] · target_latents: (B, N, h, w, c) ·
    actions: (B, N, 3) · rel_t: (B, N)."""

    ctx: jax.Array
    targets: jax.Array
    target_latents: jax.Array
    actions: jax.Array
    rel_t: jax.Array


def frame_loss(x0, target_latent, pred_img, target_img, cfg: ACCConfig, lpips_params, lpips_cfg: LPIPSConfig,
               clip: bool = False):
    """Per-sample loss and latent mse of one frame -> ((B,), (B,)).

    x0, target_latent: (B, h, w, c); pred_img, target_img: (B, H, W, 3) in [−1, 1]. "lpips" and
    "pixel_l1" / "pixel_l2" compare the decoded images (the prediction clipped first with `clip`);
    "l1"/"l2" compare latents, as the reference's mse term does.
    """
    diff = x0 - target_latent
    mse = jnp.mean(diff**2, axis=(1, 2, 3))
    if cfg.loss == "l2":
        return mse, mse
    if cfg.loss == "l1":
        return jnp.mean(jnp.abs(diff), axis=(1, 2, 3)), mse
    if cfg.loss in ("pixel_l1", "pixel_l2"):
        e = (jnp.clip(pred_img, -1, 1) if clip else pred_img) - target_img
        return jnp.mean(e**2 if cfg.loss == "pixel_l2" else jnp.abs(e), axis=(1, 2, 3)), mse
    if cfg.lpips_scale == "[0,255]":
        # The reference clips the decode and feeds LPIPS 0..255 pixels although LPIPS expects [−1, 1].
        pred_img = (jnp.clip(pred_img, -1, 1) + 1) * 127.5
        target_img = (jnp.clip(target_img, -1, 1) + 1) * 127.5
    elif clip:
        # The reference clips the VAE decode. With a pixel tokenizer (latents are pixels) a clip
        # would zero the gradient of exactly the out-of-range pixels post-training must pull back.
        pred_img = jnp.clip(pred_img, -1, 1)
    return lpips(lpips_params, lpips_cfg, pred_img, target_img), mse


def rollout_loss(lora_params, frozen: Frozen, setup: ACCSetup, batch: RolloutBatch, k, start_noise, dropout_key,
                 schedule: D.Schedule | None = None, lora_scale=None, renoise=None):
    """The ACC objective for one batch at truncation index k.

    start_noise: (N, B, h, w, c) · k: () int respaced index · dropout_key: None (no dropout) or a
    key · lora_scale: α/r (None: the config's) · renoise: (N, B, h, w, c), the fresh noise of
    `context_state="renoised"` (unused otherwise). Returns (mean loss, (loss (B,), latent mse (B,),
    the states pushed into the context (B, N, h, w, c))).
    """
    cfg, model_cfg = setup.acc, setup.model
    s = cfg.schedule() if schedule is None else schedule
    s_inf = cfg.inference_schedule()
    top = s.num_steps - 1
    fixed_lora = jax.tree_util.tree_map(jax.lax.stop_gradient, lora_params)
    clip = cfg.lpips_clip == "always" or (cfg.lpips_clip == "vae" and setup.tokenizer.kind == "vae")

    def step(context, inp):
        tau, noise, fresh, y, r, target, target_latent = inp

        def denoiser(adapters, key):
            """fn(x, t); with a key, a fresh dropout mask per call (folded with the timestep)."""
            def fn(x, t):
                kt = None if key is None else jax.random.fold_in(key, t[0])
                return cdit.apply(lora.inject(frozen.params, adapters, cfg.lora, kt, lora_scale), model_cfg, x, t, y, context, r,
                                  cdit.inference_noise(model_cfg))
            return fn

        dk = None if dropout_key is None else jax.random.fold_in(dropout_key, tau)
        chain_key, live_key = (None, None) if dk is None else jax.random.split(dk)
        x_k = jax.lax.stop_gradient(D.sample(denoiser(fixed_lora, chain_key), s, noise, start=top, stop=k + 1))
        t_k = jnp.full((x_k.shape[0],), s.timestep_map[k])
        eps, _ = D.split_output(denoiser(lora_params, live_key)(x_k, t_k), x_k.shape[-1])
        x0 = D.predict_xstart(s, x_k, k, eps)
        if cfg.context_state == "ic":
            state = jax.lax.stop_gradient(D.sample(denoiser(fixed_lora, None), s_inf, noise))
        elif cfg.context_state == "renoised":
            below = D.q_sample(s, x0, jnp.maximum(k - 1, 0), fresh)
            state = jax.lax.stop_gradient(jnp.where(k > 0, below, x0))
        else:
            state = jax.lax.stop_gradient(x0)
        pred_img = tokenizer_decode(frozen.tok_params, setup.tokenizer, x0)
        loss, mse = frame_loss(x0, target_latent, pred_img, target, cfg, frozen.lpips, setup.lpips, clip)
        context = jnp.concatenate([context[:, 1:], state[:, None]], axis=1)
        return context, (loss, mse, state)

    b = batch
    if cfg.context_state == "renoised" and renoise is None:
        raise ValueError('context_state "renoised" needs the fresh noise `renoise` (N, B, h, w, c)')
    fresh = start_noise if renoise is None else renoise  # read only by "renoised": any array of the shape serves
    xs = (jnp.arange(b.actions.shape[1]), start_noise, fresh, jnp.swapaxes(b.actions, 0, 1),
          jnp.swapaxes(b.rel_t, 0, 1), jnp.swapaxes(b.targets, 0, 1), jnp.swapaxes(b.target_latents, 0, 1))
    _, (losses, mses, states) = jax.lax.scan(step, b.ctx, xs)
    per_sample, mse = jnp.mean(losses, axis=0), jnp.mean(mses, axis=0)
    return jnp.mean(per_sample), (per_sample, mse, jnp.swapaxes(states, 0, 1))


def prepare_batch(batch: dict, tok_params, tok_cfg: TokenizerConfig):
    """-> (ctx latents, target images, target latents) from whichever of latents / images the
    batch carries (missing ones are encoded / decoded through the tokenizer, as the reference does)."""
    def over_frames(f, a):
        b, n = a.shape[:2]
        out = f(tok_params, tok_cfg, a.reshape((b * n,) + a.shape[2:]))
        return out.reshape((b, n) + out.shape[1:])

    ctx = batch["obs_latents"] if "obs_latents" in batch else over_frames(tokenizer_encode, batch["obs"])
    tl = batch["target_latents"] if "target_latents" in batch else over_frames(tokenizer_encode, batch["targets"])
    targets = batch["targets"] if "targets" in batch else over_frames(tokenizer_decode, tl)
    return ctx, targets, tl


def init_state(key, base_params: dict, cfg: ACCConfig) -> dict:
    """Trainable state: LoRA adapters (peft init) and their AdamW moments."""
    adapters = lora.init(key, base_params, cfg.lora)
    return {"lora": adapters, "opt": optim.adamw_init(adapters), "guard": guard.init()}


def truncation_index(key: jax.Array, num_steps: int) -> jax.Array:
    """The step's truncation index k: () int32, uniform over the respaced training steps 0..K−1."""
    return jax.random.randint(key, (), 0, num_steps)


def acc_step(state: dict, batch: dict, key: jax.Array, frozen: Frozen, setup: ACCSetup,
             hypers: Hypers | None = None) -> tuple[dict, dict]:
    """One ACC + ICSD update of the LoRA adapters. The truncation index, start noises and
    dropout masks come from key; hypers: the float settings (None: `setup.acc.hypers()`,
    folded in as constants)."""
    cfg = setup.acc
    h = cfg.hypers() if hypers is None else hypers
    s = cfg.schedule()
    kk, kn, kd = jax.random.split(key, 3)
    ctx, targets, target_latents = prepare_batch(batch, frozen.tok_params, setup.tokenizer)
    k = truncation_index(kk, s.num_steps)
    n = batch["actions"].shape[1]
    noise = jax.random.normal(kn, (n,) + ctx.shape[:1] + ctx.shape[2:], jnp.float32)
    dropout_key = kd if cfg.lora.dropout > 0 else None
    # the re-noising draws from a key of its own, so the other settings keep their random streams
    renoise = (jax.random.normal(jax.random.fold_in(key, 3), noise.shape, jnp.float32)
               if cfg.context_state == "renoised" else None)
    data = RolloutBatch(ctx, targets, target_latents, batch["actions"], batch["rel_t"])
    (loss, (per, mse, _)), grads = jax.value_and_grad(rollout_loss, has_aux=True)(
        state["lora"], frozen, setup, data, k, noise, dropout_key, s, h.lora_scale, renoise
    )
    lr = optim.constant(state["opt"].step, h.lr)
    new_lora, opt, stats = optim.adamw_update(grads, state["opt"], state["lora"], cfg.adamw, lr=lr,
                                              weight_decay=h.weight_decay, clip_norm=h.clip_norm)
    metrics = {"loss": loss, "latent_mse": jnp.mean(mse), "k": k, "grad_norm": stats["grad_norm"], "lr": stats["lr"]}
    return guard.apply(state, {"lora": new_lora, "opt": opt}, loss, stats["grad_norm"], new_lora, cfg.on_nonfinite), metrics


def make_acc_step(setup: ACCSetup, donate: bool = True):
    """jit(acc_step) with `setup` bound: f(state, batch, key, frozen, hypers=None) -> (state, metrics)."""
    def step(state, batch, key, frozen, hypers=None):
        return acc_step(state, batch, key, frozen, setup, hypers)
    return jax.jit(step, donate_argnums=(0,) if donate else ())


def merged_params(base_params: dict, lora_params: dict, cfg: ACCConfig) -> dict:
    """Backbone with the adapters folded in, for inference."""
    return lora.merge(base_params, lora_params, cfg.lora)


