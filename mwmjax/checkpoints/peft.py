"""peft's LoRA adapter folders (`adapter_config.json` + `adapter_model.safetensors`) <->
`mwmjax.lora`'s adapter sets, both ways through one key table.

peft names each adapter tensor after the torch module it adapts, on NWM's CDiT: the table maps
an adapter's path in the parameter tree (and, for the stacked block Linears, the block) to that
module, and `peft_name` spells the tensor's name. peft stores A as (r, in) and B as (out, r);
here they are (…, in, r) and (…, r, out).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mwmjax.checkpoints.nwm import linear_module_names
from mwmjax.checkpoints.tensors import load_safetensors, save_safetensors
from mwmjax.errors import MWMError, damaged, read_json_object
from mwmjax.files import atomic_write
from mwmjax.lora import LoRAConfig, subtree, target_paths
from mwmjax.shipped import ADAPTER_FILES

PEFT_PREFIX = "base_model.model."
CONFIG_FILE, WEIGHTS_FILE = ADAPTER_FILES


def peft_name(module: str, ab: str) -> str:
    """peft's name of the "A" or "B" tensor of the adapter on torch module `module`."""
    return f"{PEFT_PREFIX}{module}.lora_{ab}.weight"


def key_table(params: dict, paths) -> list[tuple[str, str, int | None]]:
    """(torch module, adapter path, block index or None) for every Linear the adapters at `paths`
    of a CDiT tree adapt: a stacked block Linear (kernel (depth, in, out)) adapts one module per
    block, any other Linear one module (index None)."""
    names = linear_module_names(params)
    rows = []
    for path in paths:
        stacked = subtree(params, path)["kernel"].ndim == 3
        rows += [(module, path, i if stacked else None) for i, module in enumerate(names[path])]
    return rows


def save_peft(directory, lora: dict, cfg: LoRAConfig, params: dict) -> None:
    """Write peft's `adapter_config.json` + `adapter_model.safetensors` (torch names, (r, in) and
    (out, r) layouts) into `directory`, atomically per file."""
    tensors = {}
    for module, path, i in key_table(params, lora):
        for ab in "AB":
            w = np.asarray(lora[path][ab])
            tensors[peft_name(module, ab)] = np.ascontiguousarray((w if i is None else w[i]).T)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = {
        "peft_type": "LORA", "r": cfg.r, "lora_alpha": cfg.alpha, "lora_dropout": cfg.dropout,
        "target_modules": list(cfg.target_modules), "bias": "none", "fan_in_fan_out": False,
        "init_lora_weights": True, "use_rslora": False, "use_dora": False, "inference_mode": True,
        "base_model_name_or_path": None, "task_type": None,
    }
    with atomic_write(directory / CONFIG_FILE) as tmp:
        Path(tmp).write_text(json.dumps(config, indent=2))
    save_safetensors(directory / WEIGHTS_FILE, tensors, metadata={"format": "pt"})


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
    cfg_path, w_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    if not cfg_path.exists() or not w_path.exists():
        raise MWMError(f"{directory} is not a peft adapter folder: need {CONFIG_FILE} and {WEIGHTS_FILE}")
    cfg = _read_adapter_config(cfg_path)
    tensors = load_safetensors(w_path, verify)
    found: dict[str, dict[str, list]] = {}
    stacked: dict[str, bool] = {}
    for module, path, i in key_table(params, target_paths(params, cfg)):
        fan_in, fan_out = subtree(params, path)["kernel"].shape[-2:]
        ka, kb = peft_name(module, "A"), peft_name(module, "B")
        if ka not in tensors or kb not in tensors:
            raise MWMError(f"{w_path}: adapter for {module} is missing ({ka})")
        if tensors[ka].shape != (cfg.r, fan_in) or tensors[kb].shape != (fan_out, cfg.r):
            raise MWMError(f"{w_path}: adapter for {module} has A {tensors[ka].shape} and B {tensors[kb].shape}; "
                           f"rank {cfg.r} ({cfg_path.name}) on a ({fan_out}, {fan_in}) Linear needs "
                           f"{(cfg.r, fan_in)} and {(fan_out, cfg.r)}")
        ab, stacked[path] = found.setdefault(path, {"A": [], "B": []}), i is not None
        ab["A"].append(tensors.pop(ka).T)
        ab["B"].append(tensors.pop(kb).T)
    if tensors:
        raise MWMError(f"{w_path}: unexpected adapter tensors {sorted(tensors)[:4]} for target_modules "
                       f"{list(cfg.target_modules)}")
    return {path: {k: jnp.asarray(np.stack(v) if stacked[path] else v[0], jnp.float32) for k, v in ab.items()}
            for path, ab in found.items()}, cfg
