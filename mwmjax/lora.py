"""LoRA adapters (peft semantics) on the CDiT's Linear layers, default: every adaLN modulation.

An adapter set is a dict {path: {"A": (…, in, r), "B": (…, r, out)}} keyed by the "."-joined
path of the target Linear in the parameter tree (stacked block Linears carry the leading depth
axis). `inject` puts the adapters into a copy of the base tree for `nn.linear` to apply unmerged
(the form training differentiates); `merge` folds them into the base kernels for inference.
Targets are peft `target_modules` matched against NWM's torch module names, so an adapter saved
by peft on NWM's CDiT loads here and ours loads in peft.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import config
from mwmjax.checkpoints.nwm import linear_module_names
from mwmjax.checkpoints.tensors import load_safetensors, save_safetensors
from mwmjax.errors import MWMError, damaged, read_json_object
from mwmjax.files import atomic_write

PEFT_PREFIX = "base_model.model."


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


def _get(tree, path: str):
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
        kern = _get(params, path)["kernel"]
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


# ---------------------------------------------------------------------------- peft format
def save_peft(directory, lora: dict, cfg: LoRAConfig, params: dict) -> None:
    """Write peft's `adapter_config.json` + `adapter_model.safetensors` (torch names, (r, in) and
    (out, r) layouts) into `directory`, atomically per file."""
    names = linear_module_names(params)
    tensors = {}
    for path, ab in lora.items():
        a, b = np.asarray(ab["A"]), np.asarray(ab["B"])
        for idx, module in enumerate(names[path]):
            ai, bi = (a[idx], b[idx]) if a.ndim == 3 else (a, b)
            tensors[f"{PEFT_PREFIX}{module}.lora_A.weight"] = np.ascontiguousarray(ai.T)
            tensors[f"{PEFT_PREFIX}{module}.lora_B.weight"] = np.ascontiguousarray(bi.T)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = {
        "peft_type": "LORA", "r": cfg.r, "lora_alpha": cfg.alpha, "lora_dropout": cfg.dropout,
        "target_modules": list(cfg.target_modules), "bias": "none", "fan_in_fan_out": False,
        "init_lora_weights": True, "use_rslora": False, "use_dora": False, "inference_mode": True,
        "base_model_name_or_path": None, "task_type": None,
    }
    with atomic_write(directory / "adapter_config.json") as tmp:
        Path(tmp).write_text(json.dumps(config, indent=2))
    save_safetensors(directory / "adapter_model.safetensors", tensors, metadata={"format": "pt"})


def _read_adapter_config(cfg_path: Path) -> LoRAConfig:
    """peft's adapter_config.json -> LoRAConfig; a damaged or foreign file is an MWMError."""
    pc = read_json_object(cfg_path, "a peft adapter config")
    if pc.get("peft_type", "LORA") != "LORA" or pc.get("use_dora") or pc.get("use_rslora"):
        raise MWMError(f"{cfg_path}: only plain LoRA adapters are supported (no DoRA / rsLoRA)")
    targets = pc.get("target_modules")
    targets = (targets,) if isinstance(targets, str) else tuple(targets) if isinstance(targets, list) else ()
    try:
        return LoRAConfig(r=int(pc["r"]), alpha=float(pc["lora_alpha"]), dropout=float(pc.get("lora_dropout") or 0.0),
                          target_modules=targets)
    except (KeyError, TypeError, ValueError, MWMError) as e:  # a missing key, a value of the wrong type
        raise damaged(cfg_path, f"not a peft LoRA config: {type(e).__name__}: {str(e):.120}") from None


def load_peft(directory, params: dict, verify: bool = True) -> tuple[dict, LoRAConfig]:
    """Read a peft LoRA adapter saved on NWM's CDiT -> (adapters, config). Every adapter is
    checked against its target's shape; verify: check the weights' checksum when they have one."""
    directory = Path(directory)
    cfg_path, w_path = directory / "adapter_config.json", directory / "adapter_model.safetensors"
    if not cfg_path.exists() or not w_path.exists():
        raise MWMError(f"{directory} is not a peft adapter folder: need adapter_config.json and adapter_model.safetensors")
    cfg = _read_adapter_config(cfg_path)
    targets = cfg.target_modules
    tensors = load_safetensors(w_path, verify)
    names = linear_module_names(params)
    lora, used = {}, set()
    for path in target_paths(params, cfg):
        fan_in, fan_out = _get(params, path)["kernel"].shape[-2:]
        a_list, b_list = [], []
        for module in names[path]:
            ka, kb = f"{PEFT_PREFIX}{module}.lora_A.weight", f"{PEFT_PREFIX}{module}.lora_B.weight"
            if ka not in tensors or kb not in tensors:
                raise MWMError(f"{w_path}: adapter for {module} is missing ({ka})")
            if tensors[ka].shape != (cfg.r, fan_in) or tensors[kb].shape != (fan_out, cfg.r):
                raise MWMError(f"{w_path}: adapter for {module} has A {tensors[ka].shape} and B {tensors[kb].shape}; "
                               f"rank {cfg.r} ({cfg_path.name}) on a ({fan_out}, {fan_in}) Linear needs "
                               f"{(cfg.r, fan_in)} and {(fan_out, cfg.r)}")
            a_list.append(tensors[ka].T)
            b_list.append(tensors[kb].T)
            used.update((ka, kb))
        stacked = _get(params, path)["kernel"].ndim == 3
        lora[path] = {
            "A": jnp.asarray(np.stack(a_list) if stacked else a_list[0], jnp.float32),
            "B": jnp.asarray(np.stack(b_list) if stacked else b_list[0], jnp.float32),
        }
    extra = sorted(set(tensors) - used)
    if extra:
        raise MWMError(f"{w_path}: unexpected adapter tensors {extra[:4]} for target_modules {list(targets)}")
    return lora, cfg
