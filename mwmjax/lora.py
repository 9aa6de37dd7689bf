"""LoRA adapters (peft semantics) on the CDiT's Linear layers, default: every adaLN modulation.

An adapter set is a dict {path: {"A": (…, in, r), "B": (…, r, out)}} keyed by the "."-joined
path of the target Linear in the parameter tree (stacked block Linears carry the leading depth
axis). `inject` puts the adapters into a copy of the base tree for `nn.linear` to apply unmerged
(the form training differentiates); `merge` folds them into the base kernels for inference.
Targets are peft `target_modules` matched against NWM's torch module names, so an adapter saved
by peft on NWM's CDiT loads here and ours loads in peft (`mwmjax.checkpoints.peft`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import config
from mwmjax.checkpoints.nwm import linear_module_names
from mwmjax.errors import MWMError


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    r: int = 64
    alpha: float = 16.0
    dropout: float = 0.1
    target_modules: tuple[str, ...] = ("adaLN_modulation.1",)

    def __post_init__(self):
        if isinstance(self.r, bool) or not isinstance(self.r, int) or self.r < 1:
            raise MWMError(f"LoRA rank r must be an integer >= 1, got {self.r!r}")
        if not math.isfinite(self.alpha):
            raise MWMError(f"LoRA alpha must be a finite number, got {self.alpha!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise MWMError(f"LoRA dropout must be in [0, 1), got {self.dropout!r}")
        if not self.target_modules or not all(isinstance(t, str) and t for t in self.target_modules):
            raise MWMError(f"LoRA target_modules must be non-empty module names, got {self.target_modules!r}")

    @property
    def scale(self) -> float:
        return self.alpha / self.r

    def to_dict(self) -> dict:
        return config.to_dict(self)

    @staticmethod
    def from_dict(d: dict) -> LoRAConfig:
        return config.from_dict(LoRAConfig, d, "lora")


def _matches(module: str, targets) -> bool:
    return any(module == t or module.endswith("." + t) for t in targets)


def subtree(tree, path: str):
    """The node at a "."-joined path of a tree ("blocks.adaLN_modulation")."""
    for k in path.split("."):
        tree = tree[k]
    return tree


def target_paths(params: dict, cfg: LoRAConfig) -> list[str]:
    """Paths of the Linears whose NWM module name matches a target (peft's suffix rule)."""
    paths = [p for p, names in linear_module_names(params).items() if _matches(names[0], cfg.target_modules)]
    if not paths:
        raise MWMError(f"LoRA target_modules {list(cfg.target_modules)} match no Linear of the model")
    return paths


def init(key: jax.Array, params: dict, cfg: LoRAConfig) -> dict:
    """peft's init: A kaiming-uniform(a=√5) i.e. U(±1/√in), B zeros."""
    out = {}
    for j, path in enumerate(target_paths(params, cfg)):
        kern = subtree(params, path)["kernel"]
        lead, (fan_in, fan_out) = kern.shape[:-2], kern.shape[-2:]
        bound = 1.0 / math.sqrt(fan_in)
        a = jax.random.uniform(jax.random.fold_in(key, j), lead + (fan_in, cfg.r), jnp.float32, -bound, bound)
        out[path] = {"A": a, "B": jnp.zeros(lead + (cfg.r, fan_out), jnp.float32)}
    return out


def _replace(tree: dict, path: str, fn) -> dict:
    """A shallow-copied tree with the node at `path` replaced by fn(node)."""
    head, _, rest = path.partition(".")
    new = dict(tree)
    new[head] = fn(tree[head]) if not rest else _replace(tree[head], rest, fn)
    return new


def inject(params: dict, lora: dict, cfg: LoRAConfig, dropout_key: jax.Array | None = None, scale=None) -> dict:
    """Base params with the adapters attached for `nn.linear`; dropout only when a key is given.
    scale: α/r, cfg.scale unless given (a traced value: a sweep's per-run α)."""
    scale = cfg.scale if scale is None else scale
    for j, (path, ab) in enumerate(sorted(lora.items())):
        lead = ab["A"].shape[:-2]

        def attach(lin, ab=ab, lead=lead, j=j):
            new = {**lin, "lora_A": ab["A"], "lora_B": ab["B"], "lora_scale": jnp.full(lead, scale, jnp.float32)}
            if dropout_key is not None and cfg.dropout > 0:
                k = jax.random.fold_in(dropout_key, j)
                keys = jax.random.split(k, int(np.prod(lead))).reshape(lead + (2,)) if lead else k
                new["lora_dropout"] = {"key": keys, "rate": jnp.full(lead, cfg.dropout, jnp.float32)}
            return new

        params = _replace(params, path, attach)
    return params


def merge(params: dict, lora: dict, cfg: LoRAConfig) -> dict:
    """Fold the adapters into the base kernels: W' = W + (α/r)·A·B."""
    for path, ab in lora.items():
        params = _replace(params, path, lambda lin, ab=ab: {**lin, "kernel": lin["kernel"] + cfg.scale * ab["A"] @ ab["B"]})
    return params
