"""Gaussian diffusion with NWM's (IDDPM/DiT) conventions: linear betas, respacing, learned-range
variance, ancestral (DDPM) and DDIM steps, the sampler loop, and the Stage I loss
(docs/design.md §3).

The schedule is computed in float64 on the host (as the reference does with numpy) and stored as
float32 arrays in a pytree; each step gathers coefficients at a respaced index `i` and feeds the
denoiser the original step `timestep_map[i]`. A denoiser is `fn(x_t, t_original) -> model_output`
with model_output (B, H, W, 2C) (ε, v) for learned sigma or (B, H, W, C) (ε only).

Exactly one loop runs a sampler over a denoiser: `sample` (DDIM or DDPM, static or traced
bounds, noise from an array, a key or per-row keys). `ddim_sample` / `ddpm_sample`, the world
model's `predict`, the planner's rollouts and ACC's truncated chains all call it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.errors import MWMError

Denoiser = Callable[[jax.Array, jax.Array], jax.Array]


class Schedule(NamedTuple):
    """A (respaced) diffusion process; every array has shape (K,) for K kept steps."""

    timestep_map: jax.Array  # int32 original step index of each respaced step
    betas: jax.Array
    alphas_cumprod: jax.Array
    alphas_cumprod_prev: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    sqrt_recip_alphas_cumprod: jax.Array
    sqrt_recipm1_alphas_cumprod: jax.Array
    posterior_variance: jax.Array
    posterior_log_variance_clipped: jax.Array
    posterior_mean_coef1: jax.Array
    posterior_mean_coef2: jax.Array
    log_betas: jax.Array

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


# ---------------------------------------------------------------------------- schedules
def linear_betas(num_steps: int = 1000) -> np.ndarray:
    scale = 1000.0 / num_steps
    return np.linspace(scale * 1e-4, scale * 0.02, num_steps, dtype=np.float64)


def space_timesteps(num_steps: int, section_counts) -> list[int]:
    """IDDPM's respacing: "ddimN", a comma list of per-section counts, or a list of ints.
    Returns the sorted kept original step indices."""
    if isinstance(section_counts, str):
        if section_counts.startswith("ddim"):
            desired = int(section_counts[len("ddim") :])
            for i in range(1, num_steps):
                if len(range(0, num_steps, i)) == desired:
                    return list(range(0, num_steps, i))
            raise ValueError(f"cannot create exactly {desired} steps with an integer stride over {num_steps}")
        section_counts = [int(x) for x in section_counts.split(",") if x]
    size_per, extra = divmod(num_steps, len(section_counts))
    start, steps = 0, []
    for i, count in enumerate(section_counts):
        size = size_per + (1 if i < extra else 0)
        if size < count:
            raise ValueError(f"cannot divide a section of {size} steps into {count}")
        stride = 1 if count <= 1 else (size - 1) / (count - 1)
        cur = 0.0
        for _ in range(count):
            steps.append(start + round(cur))
            cur += stride
        start += size
    return sorted(set(steps))


def schedule_arrays(kept: list[int], num_steps: int = 1000) -> dict[str, np.ndarray]:
    """Every array of the process that keeps the original steps `kept`, in float64 on the host
    (respaced betas 1 − ᾱ_k / ᾱ_previous_kept), plus the int `timestep_map`."""
    kept = sorted(int(k) for k in kept)
    if not kept or kept[0] < 0 or kept[-1] >= num_steps:
        raise ValueError(f"kept steps must lie in [0, {num_steps}), got {kept[:3]}...{kept[-3:]}")
    ac_full = np.cumprod(1.0 - linear_betas(num_steps))
    kept_ac = ac_full[kept]
    betas = 1.0 - kept_ac / np.append(1.0, kept_ac[:-1])
    alphas = 1.0 - betas
    ac = np.cumprod(alphas)  # recomputed from the respaced betas, as the reference does
    ac_prev = np.append(1.0, ac[:-1])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    # log of the posterior variance, its 0 at the first step replaced by the next entry
    post_logvar = np.log(np.append(post_var[1], post_var[1:])) if len(kept) > 1 else np.log(betas)
    return {
        "timestep_map": np.asarray(kept, np.int64),
        "betas": betas,
        "alphas_cumprod": ac,
        "alphas_cumprod_prev": ac_prev,
        "sqrt_alphas_cumprod": np.sqrt(ac),
        "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - ac),
        "sqrt_recip_alphas_cumprod": np.sqrt(1.0 / ac),
        "sqrt_recipm1_alphas_cumprod": np.sqrt(1.0 / ac - 1),
        "posterior_variance": post_var,
        "posterior_log_variance_clipped": post_logvar,
        "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
        "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
        "log_betas": np.log(betas),
    }


def schedule_from_steps(kept: list[int], num_steps: int = 1000) -> Schedule:
    """The float32 device schedule of `schedule_arrays` (coefficients rounded from float64, as the
    reference does when it gathers its numpy arrays into float32 tensors)."""
    arrs = schedule_arrays(kept, num_steps)
    return Schedule(**{
        k: jnp.asarray(v, jnp.int32) if k == "timestep_map" else jnp.asarray(v, jnp.float32)
        for k, v in arrs.items()
    })


def kept_steps(respacing: str | None = "250", num_steps: int = 1000) -> list[int]:
    """The original steps NWM's `create_diffusion(respacing)` keeps; None/"" means all."""
    if respacing in (None, ""):
        return list(range(num_steps))
    return space_timesteps(num_steps, respacing)


def make_schedule(respacing: str | None = "250", num_steps: int = 1000) -> Schedule:
    """The process NWM's `create_diffusion(respacing)` builds; None/"" means all `num_steps`."""
    return schedule_from_steps(kept_steps(respacing, num_steps), num_steps)



def trailing_steps(k: int, num_steps: int = 1000) -> list[int]:
    """K original steps spaced evenly down from the last one (Lin et al. 2024, "trailing"):
    k = 1 -> [999], k = 2 -> [499, 999], k = 5 -> [199, 399, 599, 799, 999]. NWM's respacing of
    k = 1 keeps only step 0 (the model at t = 0 on pure noise); here the first step always starts
    from t = num_steps − 1, so even one step is a sampler."""
    if not 1 <= k <= num_steps:
        raise MWMError(f"trailing spacing needs 1 <= steps <= {num_steps}, got {k}")
    return sorted(int(round(t)) - 1 for t in np.arange(num_steps, 0, -num_steps / k))


SAMPLER_KINDS = ("ddim", "ddpm")
SPACINGS = ("nwm", "trailing")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How a prediction is sampled: kind "ddim" (with η) or "ddpm", over `steps` steps kept by
    `spacing`: "nwm" is NWM's respacing str(steps), evenly from step 0 to 999 (DDIM 5 keeps 0, 250,
    500, 749, 999), which for one step keeps step 0 alone; "trailing" keeps steps ending at 999 and
    none at 0 (`trailing_steps`), so "ddim1-trailing" is a true one-step sampler. Hashable, so it is a
    static argument of jit.

    The text form, read by `parse` (the command line's only sampler parser) and written by `text`:
    "ddim5", "ddpm250", "ddim10:0.5" (η 0.5), "ddim1-trailing"."""

    kind: str = "ddim"
    steps: int = 5
    eta: float = 0.0
    spacing: str = "nwm"

    def __post_init__(self):
        if self.kind not in SAMPLER_KINDS:
            raise MWMError(f"sampler kind must be one of {SAMPLER_KINDS}, got {self.kind!r}")
        if self.steps < 1:
            raise MWMError(f"sampler steps must be >= 1, got {self.steps}")
        if self.spacing not in SPACINGS:
            raise MWMError(f"sampler spacing must be one of {SPACINGS}, got {self.spacing!r}")

    @property
    def name(self) -> str:
        """For tables and figures: "DDIM 5", "DDIM 1 (trailing)"."""
        return f"{self.kind.upper()} {self.steps}" + (" (trailing)" if self.spacing == "trailing" else "") + \
            (f" η {self.eta:g}" if self.eta else "")

    @property
    def text(self) -> str:
        """The form `parse` reads, also the key of a sampler's results in metrics files."""
        return f"{self.kind}{self.steps}" + ("-trailing" if self.spacing == "trailing" else "") + \
            (f":{self.eta:g}" if self.eta else "")

    @property
    def noisy(self) -> bool:
        """Whether a step draws fresh noise (DDPM, or DDIM with η > 0); deterministic DDIM draws none."""
        return self.kind == "ddpm" or self.eta != 0.0

    def kept(self, num_steps: int = 1000) -> list[int]:
        """The original diffusion steps the sampler visits, ascending."""
        if self.spacing == "trailing":
            return trailing_steps(self.steps, num_steps)
        return kept_steps(str(self.steps), num_steps)

    def schedule(self, num_steps: int = 1000) -> Schedule:
        return schedule_from_steps(self.kept(num_steps), num_steps)

    @staticmethod
    def parse(text: str) -> SamplerConfig:
        t = text.strip().lower().replace(" ", "")
        eta = 0.0
        if ":" in t:
            t, e = t.split(":", 1)
            try:
                eta = float(e)
            except ValueError:
                raise MWMError(f"cannot parse sampler {text!r}: η after ':' must be a number") from None
        spacing = "nwm"
        if t.endswith("-trailing"):
            t, spacing = t[: -len("-trailing")], "trailing"
        for kind in SAMPLER_KINDS:
            if t.startswith(kind) and t[len(kind):].isdigit():
                return SamplerConfig(kind, int(t[len(kind):]), eta, spacing)
        raise MWMError(f"cannot parse sampler {text!r}: use e.g. ddim5, ddim25, ddpm250, ddim10:0.5, ddim1-trailing")

# ---------------------------------------------------------------------------- one-step maths
def _at(arr: jax.Array, i, x: jax.Array) -> jax.Array:
    """Gather arr[i] for a scalar or (B,) index and broadcast against x (B, ...)."""
    v = arr[i]
    v = jnp.broadcast_to(v, (x.shape[0],)) if v.ndim == 0 else v
    return v.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)


def q_sample(s: Schedule, x_start, i, noise):
    """Diffuse x_start to respaced step i: √ᾱ·x0 + √(1−ᾱ)·ε."""
    return _at(s.sqrt_alphas_cumprod, i, x_start) * x_start + _at(s.sqrt_one_minus_alphas_cumprod, i, x_start) * noise


def predict_xstart(s: Schedule, x_t, i, eps):
    """x̂0 = √(1/ᾱ)·x_t − √(1/ᾱ − 1)·ε (never clipped: latents are unbounded)."""
    return _at(s.sqrt_recip_alphas_cumprod, i, x_t) * x_t - _at(s.sqrt_recipm1_alphas_cumprod, i, x_t) * eps


def predict_eps(s: Schedule, x_t, i, x0):
    return (_at(s.sqrt_recip_alphas_cumprod, i, x_t) * x_t - x0) / _at(s.sqrt_recipm1_alphas_cumprod, i, x_t)


def q_posterior(s: Schedule, x_start, x_t, i):
    """Mean and clipped log-variance of q(x_{t−1} | x_t, x_0)."""
    mean = _at(s.posterior_mean_coef1, i, x_t) * x_start + _at(s.posterior_mean_coef2, i, x_t) * x_t
    return mean, _at(s.posterior_log_variance_clipped, i, x_t)


def split_output(model_output, channels: int):
    """(B, H, W, 2C) -> (ε, v) (v None without learned sigma)."""
    if model_output.shape[-1] == 2 * channels:
        return model_output[..., :channels], model_output[..., channels:]
    return model_output, None


def p_mean_variance(s: Schedule, model_output, x_t, i):
    """Learned-range variance: log σ² = f·log β + (1−f)·posterior_log_var_clipped, f = (v+1)/2.
    Returns dict(mean, log_variance, pred_xstart, eps)."""
    eps, v = split_output(model_output, x_t.shape[-1])
    if v is None:  # fixed-large variance (IDDPM's default without learned sigma)
        fixed_large = jnp.log(jnp.concatenate([s.posterior_variance[1:2], s.betas[1:]]))
        logvar = jnp.broadcast_to(_at(fixed_large, i, x_t), x_t.shape)
    else:
        frac = (v + 1) / 2
        logvar = frac * _at(s.log_betas, i, x_t) + (1 - frac) * _at(s.posterior_log_variance_clipped, i, x_t)
    x0 = predict_xstart(s, x_t, i, eps)
    mean, _ = q_posterior(s, x0, x_t, i)
    return {"mean": mean, "log_variance": logvar, "pred_xstart": x0, "eps": eps}


def _nonzero(i, x):
    """[i > 0] broadcast against x (B, ...): no noise is added at the last step."""
    return jnp.broadcast_to(jnp.asarray(i) > 0, (x.shape[0],)).reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)


def p_sample_step(s: Schedule, model_output, x_t, i, noise):
    """One ancestral step from respaced index i: mean + [i>0]·σ·noise. Returns (x_{i−1}, x̂0)."""
    out = p_mean_variance(s, model_output, x_t, i)
    return out["mean"] + _nonzero(i, x_t) * jnp.exp(0.5 * out["log_variance"]) * noise, out["pred_xstart"]


def ddim_step_from_x0(s: Schedule, x0, x_t, i, eta: float = 0.0, noise=None):
    """DDIM(η) update given x̂0 at respaced index i (ε re-derived from x̂0)."""
    eps = predict_eps(s, x_t, i, x0)
    ab, ab_prev = _at(s.alphas_cumprod, i, x_t), _at(s.alphas_cumprod_prev, i, x_t)
    sigma = eta * jnp.sqrt((1 - ab_prev) / (1 - ab)) * jnp.sqrt(1 - ab / ab_prev)
    mean = x0 * jnp.sqrt(ab_prev) + jnp.sqrt(1 - ab_prev - sigma**2) * eps
    if noise is None:
        return mean
    return mean + _nonzero(i, x_t) * sigma * noise


def ddim_step(s: Schedule, model_output, x_t, i, eta: float = 0.0, noise=None):
    """One DDIM(η) step from respaced index i. Returns (x_{i−1}, x̂0)."""
    eps, _ = split_output(model_output, x_t.shape[-1])
    x0 = predict_xstart(s, x_t, i, eps)
    return ddim_step_from_x0(s, x0, x_t, i, eta, noise), x0


# ---------------------------------------------------------------------------- samplers
def normal(key, shape) -> jax.Array:
    """jax.random.normal drawn flat and reshaped: the same values, and XLA:CPU compiles a flat
    draw faster than a 4-D one."""
    return jax.random.normal(key, (math.prod(shape),), jnp.float32).reshape(shape)


def row_normals(keys, draw, shape) -> jax.Array:
    """(B,) keys -> (B, *shape) standard normals: draw number `draw` of each row's own stream
    (`fold_in(key_b, draw)`), so a row's values never depend on the batch it is in."""
    return jax.vmap(lambda k: normal(jax.random.fold_in(k, draw), tuple(shape)))(keys)


def row_noise(keys, shape) -> Callable:
    """Per-row-key noise for `sample`: loop step j uses draw 1 + j of each row (draw 0 is
    left for the row's x_T, `row_normals(keys, 0, shape)`)."""
    return lambda j: row_normals(keys, 1 + j, shape)


def _step_noise(key, noise, shape, n):
    if noise is not None:
        if noise.shape[0] != n:
            raise ValueError(f"explicit noise must have {n} steps, got {noise.shape[0]}")
        return noise
    if key is None:
        raise ValueError("pass a PRNG key or explicit per-step noise")
    return jax.random.normal(key, (n,) + tuple(shape))


def _is_static(i) -> bool:
    return i is None or isinstance(i, (int, np.integer))


def sample(fn: Denoiser, s: Schedule, x_T, *, kind: str = "ddim", eta: float = 0.0, noise=None, start=None,
           stop=0, return_all: bool = False):
    """The sampler loop: x at respaced index `start` (default the top, K−1) stepped down to `stop`
    (inclusive), one DDIM(η) ("ddim") or ancestral ("ddpm") step per index.

    noise: the draw added at loop step j (j = 0 is the top step, K−1 − i at index i): None
    (deterministic DDIM, η = 0), an array (K, B, ...), or a function j -> (B, ...) (`row_noise`
    gives every row its own key). start/stop: ints, or traced scalars — then the loop is a
    `fori_loop` over exactly start − stop + 1 steps and one compilation serves every range.
    Returns x after the step at `stop`; with `return_all` (static bounds only) also the per-step
    samples and x̂0, stacked (steps, ...).
    """
    if kind not in ("ddim", "ddpm"):
        raise ValueError(f"sampler kind must be 'ddim' or 'ddpm', got {kind!r}")
    if noise is None and (kind == "ddpm" or eta != 0.0):
        raise ValueError(f"a {kind} sampler with eta={eta} needs noise")
    k = s.num_steps
    draw = noise if callable(noise) or noise is None else (lambda j: noise[j])

    def step(i, x):
        out = fn(x, jnp.full((x.shape[0],), s.timestep_map[i]))
        z = None if draw is None else draw(k - 1 - i)
        if kind == "ddim":
            return ddim_step(s, out, x, i, eta, z)
        return p_sample_step(s, out, x, i, z)

    start = k - 1 if start is None else start
    if _is_static(start) and _is_static(stop):
        def body(x, i):
            x_new, x0 = step(i, x)
            return x_new, (x_new, x0) if return_all else None

        x, traj = jax.lax.scan(body, x_T, jnp.arange(int(start), int(stop) - 1, -1))
        return (x, traj) if return_all else x
    if return_all:
        raise ValueError("return_all needs static start and stop")
    return jax.lax.fori_loop(0, jnp.maximum(start - stop + 1, 0), lambda j, x: step(start - j, x)[0], x_T)


def ddim_sample(fn: Denoiser, s: Schedule, x_T, *, eta: float = 0.0, key=None, noise=None, start=None, stop=0,
                return_all: bool = False):
    """DDIM(η) from respaced index `start` (default the top, K−1) down to `stop` (inclusive) —
    `sample` with the noise (η ≠ 0) drawn from `key` or given as (K, B, ...)."""
    draws = None if eta == 0.0 else _step_noise(key, noise, x_T.shape, s.num_steps)
    return sample(fn, s, x_T, kind="ddim", eta=eta, noise=draws, start=start, stop=stop, return_all=return_all)


def ddpm_sample(fn: Denoiser, s: Schedule, x_T, *, key=None, noise=None, return_all: bool = False):
    """Ancestral sampling over every respaced step, top to bottom. `noise`: (K, B, ...) draws in
    the order the loop uses them (first draw for the top step)."""
    draws = _step_noise(key, noise, x_T.shape, s.num_steps)
    return sample(fn, s, x_T, kind="ddpm", noise=draws, return_all=return_all)


# ---------------------------------------------------------------------------- Stage I loss
def normal_kl(mean1, logvar1, mean2, logvar2):
    return 0.5 * (-1.0 + logvar2 - logvar1 + jnp.exp(logvar1 - logvar2) + (mean1 - mean2) ** 2 * jnp.exp(-logvar2))


def approx_standard_normal_cdf(x):
    return 0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def discretized_gaussian_log_likelihood(x, means, log_scales):
    """log-likelihood of x in [−1, 1] under a Gaussian discretised into 255 bins."""
    centered = x - means
    inv_stdv = jnp.exp(-log_scales)
    cdf_plus = approx_standard_normal_cdf(inv_stdv * (centered + 1.0 / 255.0))
    cdf_min = approx_standard_normal_cdf(inv_stdv * (centered - 1.0 / 255.0))
    log_cdf_plus = jnp.log(jnp.maximum(cdf_plus, 1e-12))
    log_one_minus_cdf_min = jnp.log(jnp.maximum(1.0 - cdf_min, 1e-12))
    log_delta = jnp.log(jnp.maximum(cdf_plus - cdf_min, 1e-12))
    return jnp.where(x < -0.999, log_cdf_plus, jnp.where(x > 0.999, log_one_minus_cdf_min, log_delta))


def _mean_flat(a):
    return jnp.mean(a, axis=tuple(range(1, a.ndim)))


def training_losses(fn: Denoiser, s: Schedule, x_start, i, noise) -> dict:
    """Stage I terms per sample at respaced steps i (B,): mse of ε, the variational bound in bits
    per dim with ε̂ held fixed (only the variance output learns from it), loss = mse + vb."""
    x_t = q_sample(s, x_start, i, noise)
    out = fn(x_t, s.timestep_map[i])
    eps, v = split_output(out, x_start.shape[-1])
    mse = _mean_flat((noise - eps) ** 2)
    if v is None:
        return {"loss": mse, "mse": mse, "vb": jnp.zeros_like(mse)}
    frozen = jnp.concatenate([jax.lax.stop_gradient(eps), v], axis=-1)
    pm = p_mean_variance(s, frozen, x_t, i)
    true_mean, true_logvar = q_posterior(s, x_start, x_t, i)
    kl = _mean_flat(normal_kl(true_mean, true_logvar, pm["mean"], pm["log_variance"])) / math.log(2.0)
    nll = -_mean_flat(discretized_gaussian_log_likelihood(x_start, pm["mean"], 0.5 * pm["log_variance"])) / math.log(2.0)
    vb = jnp.where(jnp.asarray(i) == 0, nll, kl)
    return {"loss": mse + vb, "mse": mse, "vb": vb}
