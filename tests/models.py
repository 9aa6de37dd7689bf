"""Tiny random models shared by the planning, evaluation and service tests (built with numpy:
no compilation)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit
from mwmjax.diffusion import SamplerConfig
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.model import WorldModel
from mwmjax.planning.cem import CEMConfig
from mwmjax.tokenizer import pixel_tokenizer


def tiny_model(seed: int = 0, input_size: int = 8) -> WorldModel:
    """A random CDiT (every parameter N(0, 0.05²), so actions matter) over a 2×2-pool, 2×
    space-to-depth pixel tokenizer: 32×32 images <-> 8×8×12."""
    cfg = cdit.CDiTConfig(input_size=input_size, patch_size=2, in_channels=12, hidden_size=32, depth=1, num_heads=2,
                          context_size=4)
    shapes = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0, 0.05, s.shape), jnp.float32), shapes)
    return WorldModel(params, cfg, {}, pixel_tokenizer(space_to_depth=2, pool=2), "sim")


# The service tests' planner: small, two CEM iterations, a 2-step sampler.
SERVE_CEM = CEMConfig(num_samples=6, topk=2, iterations=2, repeats=1, len_traj=3, sampler=SamplerConfig("ddim", 2))


def random_lpips(seed: int = 0) -> dict:
    """LPIPS-shaped random weights (a test metric, not the real one)."""
    shapes = jax.eval_shape(lambda: init_lpips(jax.random.PRNGKey(0), LPIPSConfig()))
    rng = np.random.default_rng(seed)
    scale = lambda s: 1.0 / math.sqrt(math.prod(s.shape[:-1])) if len(s.shape) == 4 else 0.1  # noqa: E731
    return jax.tree_util.tree_map(lambda s: jnp.asarray(np.abs(rng.normal(0, scale(s), s.shape)), jnp.float32)
                                  if len(s.shape) == 1 else jnp.asarray(rng.normal(0, scale(s), s.shape), jnp.float32), shapes)
