"""Training an SD-VAE-architecture autoencoder (the project's `mwmjax.vae`), one jitted step.

The objective is Stable Diffusion's first stage without its adversarial term (LDM's
`LPIPSWithDiscriminator` before the discriminator starts):

    loss = l1_weight · mean|x̂ − x| + lpips_weight · LPIPS(x̂, x) + kl_weight · KL(q(z|x) ‖ N(0, I))

with x̂ decoded from a posterior draw z, images in [−1, 1], the KL summed over latent elements
and averaged over the batch (SD: kl_weight 1e-6, so the latent is nearly deterministic and its
shift and scale are fitted afterwards by `fit_latent_stats`, as SD's 0.18215 was). LPIPS needs frames of
at least 64×64; `lpips_weight = 0` skips it (e.g. for a cheap first phase on small crops).

Batch: images (B, H, W, 3) in [−1, 1], H and W divisible by the VAE's downsampling factor.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import optim, vae
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSConfig, lpips
from mwmjax.metrics import PSNR_CAP_DB
from mwmjax.train import guard


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    """A VAE training run (`mwm train vae`, the run config's `vae` section): the architecture,
    where it starts, the batches and the objective's weights."""

    arch: vae.VAEConfig = vae.VAEConfig()  # SD 1.x's by default; CPU runs set smaller block_out_channels
    init: str | None = None  # a diffusers AutoencoderKL folder to continue from (e.g. an earlier phase)
    batch_size: int = 8
    crop: int | None = None  # train on random crop×crop squares (a cheap early phase); None: whole frames
    fit_frames: int = 2048  # training frames the latent shift and scale are fitted on
    eval_frames: int = 256  # held-out frames the reconstruction PSNR / LPIPS are reported on
    lr: float = 5e-4
    weight_decay: float = 0.0
    clip_norm: float | None = 1.0
    warmup: int = 100
    steps: int = 4000
    lr_schedule: str = "warmup_cosine"  # as Stage1Config: "constant" | "warmup_constant" | "warmup_cosine"
    l1_weight: float = 1.0
    lpips_weight: float = 1.0
    kl_weight: float = 1e-6
    on_nonfinite: str = "stop"  # a non-finite step: "stop" the run | "skip" the update (mwmjax.train.guard)

    def __post_init__(self):
        guard.check_mode(self.on_nonfinite, "vae")
        if self.batch_size < 1 or self.steps < 1:
            raise MWMError(f"vae.batch_size and vae.steps must be >= 1, got {self.batch_size} and {self.steps}")
        if min(self.l1_weight, self.lpips_weight, self.kl_weight) < 0:
            raise MWMError("VAE loss weights must be >= 0")
        if self.l1_weight == 0 and self.lpips_weight == 0:
            raise MWMError("VAE training needs a reconstruction loss: l1_weight or lpips_weight > 0")

    @property
    def adamw(self) -> optim.AdamWConfig:
        return optim.AdamWConfig(lr=self.lr, weight_decay=self.weight_decay, clip_norm=self.clip_norm)

    def hypers(self) -> None:
        """None: the VAE step folds its settings in as constants (it trains one run at a time)."""
        return None


def kl_divergence(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(mean, exp(logvar)) ‖ N(0, I)) summed over all but the batch axis -> (B,)."""
    return 0.5 * jnp.sum(mean**2 + jnp.exp(logvar) - 1.0 - logvar, axis=tuple(range(1, mean.ndim)))


def loss_fn(params, vae_cfg: vae.VAEConfig, tc: VAETrainConfig, images, key, lpips_params, lpips_cfg: LPIPSConfig):
    """Mean objective over the batch and its terms (see the module doc)."""
    mean, logvar = vae.encode(params, vae_cfg, images)
    recon = vae.decode(params, vae_cfg, vae.sample_latent(key, mean, logvar))
    l1 = jnp.mean(jnp.abs(recon - images))
    kl = jnp.mean(kl_divergence(mean, logvar))
    lp = jnp.mean(lpips(lpips_params, lpips_cfg, recon, images)) if tc.lpips_weight > 0 else jnp.zeros(())
    loss = tc.l1_weight * l1 + tc.lpips_weight * lp + tc.kl_weight * kl
    return loss, {"l1": l1, "lpips": lp, "kl": kl}


def init_state(params: dict) -> dict:
    return {"params": params, "opt": optim.adamw_init(params), "guard": guard.init()}


def train_step(state: dict, images, key, lpips_params, *, vae_cfg: vae.VAEConfig, tc: VAETrainConfig,
               lpips_cfg: LPIPSConfig) -> tuple[dict, dict]:
    """One AdamW update of every VAE parameter."""
    from mwmjax.train.stage1 import learning_rate

    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state["params"], vae_cfg, tc, images, key, lpips_params, lpips_cfg)
    lr = learning_rate(tc, state["opt"].step)
    params, opt, stats = optim.adamw_update(grads, state["opt"], state["params"], tc.adamw, lr=lr)
    metrics = {"loss": loss, **aux, "grad_norm": stats["grad_norm"], "lr": stats["lr"]}
    return guard.apply(state, {"params": params, "opt": opt}, loss, stats["grad_norm"], params, tc.on_nonfinite), metrics


@dataclasses.dataclass(frozen=True)
class VAESetup:
    """The static configs a compiled VAE step is specialised on."""

    arch: vae.VAEConfig
    train: VAETrainConfig
    lpips: LPIPSConfig


def vae_step(state: dict, batch: dict, key, lpips_params, setup: VAESetup, hypers=None) -> tuple[dict, dict]:
    """`train_step` as a stage's update (mwmjax.train.stage): batch {"images": (B, H, W, 3)}; no traced settings."""
    return train_step(state, batch["images"], key, lpips_params, vae_cfg=setup.arch, tc=setup.train,
                      lpips_cfg=setup.lpips)


def make_train_step(vae_cfg: vae.VAEConfig, tc: VAETrainConfig, lpips_cfg: LPIPSConfig, donate: bool = True):
    """jit(train_step) with the configs bound: f(state, images, key, lpips_params) -> (state, metrics)."""
    def step(state, images, key, lpips_params):
        return train_step(state, images, key, lpips_params, vae_cfg=vae_cfg, tc=tc, lpips_cfg=lpips_cfg)

    return jax.jit(step, donate_argnums=(0,) if donate else ())


def fit_latent_stats(params: dict, cfg: vae.VAEConfig, images: Any, batch_size: int = 64) -> tuple[float, float]:
    """(shift_factor, scaling_factor) = (mean, 1 / std) of the posterior means over `images`
    (N, H, W, 3): the latent normalisation (z − shift) · scale that gives the diffusion model
    zero-mean, unit-variance inputs (how SD's 0.18215 was chosen; diffusers' `shift_factor`
    holds the mean, as SD3's VAE does)."""
    enc = jax.jit(lambda p, x: vae.encode(p, cfg, x)[0])
    images = np.asarray(images)
    total, total_sq, count = 0.0, 0.0, 0
    for i in range(0, len(images), batch_size):
        z = np.asarray(enc(params, jnp.asarray(images[i:i + batch_size], jnp.float32)), np.float64)
        total, total_sq, count = total + z.sum(), total_sq + (z**2).sum(), count + z.size
    mean = total / count
    std = float(np.sqrt(max(total_sq / count - mean**2, 0.0)))
    if not std > 0:
        raise MWMError("cannot fit the VAE latent scale: the posterior means have zero variance")
    return float(mean), 1.0 / std


def reconstruction_metrics(params: dict, cfg: vae.VAEConfig, images: Any, lpips_params, lpips_cfg: LPIPSConfig,
                           batch_size: int = 64) -> dict:
    """Mean PSNR (dB, capped at the 8-bit floor) and LPIPS of the posterior-mean reconstructions
    of `images` (N, H, W, 3) in [−1, 1], with their per-image standard errors."""
    from mwmjax.metrics import psnr

    @jax.jit
    def one(p, x):
        rec = jnp.clip(vae.decode(p, cfg, vae.encode(p, cfg, x)[0]), -1, 1)
        return psnr(rec, x, max_db=PSNR_CAP_DB), lpips(lpips_params, lpips_cfg, rec, x)

    images = np.asarray(images, np.float32)
    ps, ls = [], []
    for i in range(0, len(images), batch_size):
        p_, l_ = one(params, jnp.asarray(images[i:i + batch_size]))
        ps.append(np.asarray(p_))
        ls.append(np.asarray(l_))
    ps, ls = np.concatenate(ps), np.concatenate(ls)
    se = lambda a: float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else float("nan")  # noqa: E731
    return {"psnr": float(ps.mean()), "psnr_se": se(ps), "lpips": float(ls.mean()), "lpips_se": se(ls), "n": len(ps)}
