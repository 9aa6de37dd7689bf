"""Scorers: what a planner maximises over candidate rollouts.

A scorer maps a batch of N candidates to N scores (higher is better):

    scorer(terminal_latents (N, h, w, c), images (N, H, W, 3) in [−1, 1] or None,
           positions (N, L, 2), yaw (N,), goal (N, ...)) -> (N,)

`needs_image` says whether it wants the decoded terminal frames; `label` names the score in
figures (what a candidate's number is); `prepare(goal)` maps the per-episode goals (E, ...) once
to what the scorer compares against (goal features). Scorers are registered dataclass pytrees
(arrays as leaves, settings static), so they are arguments of the compiled planner.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from mwmjax import lpips as L
from mwmjax.errors import MWMError
from mwmjax.geometry import wrap_angle


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LPIPSScorer:
    """−LPIPS(terminal frame, goal image); goals are (E, H, W, 3) images in [−1, 1]."""

    params: Any
    cfg: L.LPIPSConfig = dataclasses.field(default=L.LPIPSConfig(), metadata=dict(static=True))
    needs_image = True
    label = "−LPIPS to goal"

    def prepare(self, goal):
        return L.features(self.params, self.cfg, jnp.clip(goal, -1.0, 1.0))

    def __call__(self, latents, images, positions, yaw, goal_feats):
        return -L.distance(self.params, L.features(self.params, self.cfg, images), goal_feats)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PoseScorer:
    """Model-free: −(‖final position − goal xy‖ + yaw_weight·|wrap(final yaw − goal yaw)|), goals
    (E, 3) (x, y in spacing units, yaw) in the start frame, or (E, 2) positions (yaw ignored)."""

    yaw_weight: float = dataclasses.field(default=0.0, metadata=dict(static=True))
    needs_image = False
    label = "−distance to goal pose"

    def prepare(self, goal):
        return jnp.asarray(goal, jnp.float32)

    def __call__(self, latents, images, positions, yaw, goal):
        d = jnp.linalg.norm(positions[:, -1] - goal[:, :2], axis=-1)
        if goal.shape[-1] > 2 and self.yaw_weight:
            d = d + self.yaw_weight * jnp.abs(wrap_angle(yaw - goal[:, 2]))
        return -d


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PixelScorer:
    """−mean |terminal frame − goal image| over pixels: a model-free image baseline, much
    cheaper than LPIPS (and what the tests plan with). Goals (E, H, W, 3) in [−1, 1]."""

    needs_image = True
    label = "−mean |pixel difference| to goal"

    def prepare(self, goal):
        return jnp.clip(goal, -1.0, 1.0)

    def __call__(self, latents, images, positions, yaw, goal):
        return -jnp.mean(jnp.abs(images - goal), axis=(1, 2, 3))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FunctionScorer:
    """A plain function `fn(latents, images, positions, yaw, goal) -> (N,)` as a scorer (the
    function is static: pass arrays it needs through `goal`)."""

    fn: Callable = dataclasses.field(metadata=dict(static=True))
    needs_image: bool = dataclasses.field(default=True, metadata=dict(static=True))

    @property
    def label(self) -> str:
        return getattr(self.fn, "label", None) or f"score of {getattr(self.fn, '__name__', 'the function')}"

    def prepare(self, goal):
        return goal

    def __call__(self, *args):
        return self.fn(*args)


def as_scorer(scorer):
    """A scorer object, or a plain callable wrapped in FunctionScorer."""
    if hasattr(scorer, "prepare") and hasattr(scorer, "needs_image"):
        return scorer
    if callable(scorer):
        return FunctionScorer(scorer, bool(getattr(scorer, "needs_image", True)))
    raise MWMError(f"scorer must be a callable or a scorer object, got {type(scorer).__name__}")


def default_scorer(lpips_params=None, lpips_cfg: L.LPIPSConfig | None = None) -> LPIPSScorer:
    """−LPIPS (AlexNet) with the given weights, else the pretrained ones from the user cache
    (read once per file version: `cem_plan(..., scorer=None)` in a loop does not reload them)."""
    if lpips_params is None:
        from mwmjax.cache import lpips_weights_path

        net = L.canonical_net(lpips_cfg.net if lpips_cfg else "alex")
        path = lpips_weights_path(net)
        if not path.exists():
            L.load_lpips(net)  # raises the error that says how to fetch them
        lpips_params, lpips_cfg = _cached_lpips(net, str(path), path.stat().st_mtime_ns)
    return LPIPSScorer(lpips_params, lpips_cfg or L.LPIPSConfig())


@functools.lru_cache(maxsize=4)
def _cached_lpips(net: str, path: str, mtime_ns: int):
    return L.load_lpips(net, path)
