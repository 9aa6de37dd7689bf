"""`mwm model merge BASE ADAPTER OUT` and `mwm model info MODEL`: world model files from the shell.

BASE and MODEL take what `--model` takes (a file or a shipped name, `mwmjax.shipped.MODELS`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mwmjax.commands import options as O

STORAGE = ("float32", "float16", "bfloat16")  # model.STORAGE_DTYPES (kept here: the parser imports no JAX)


def register(sub):
    p = sub.add_parser("model", help="merge a LoRA adapter into a world model; print what a model file holds",
                       description="World model files: merge a peft LoRA adapter into its base model, or print a "
                                   "model's architecture, tokenizer, dataset spec, training config and checksum.")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)

    m = msub.add_parser("merge", help="write BASE with ADAPTER merged into its kernels as one model file",
                        description="Write BASE with the peft adapter ADAPTER folded into its kernels as one world "
                                    "model file OUT (written to a temporary name, then renamed). Loading OUT gives the "
                                    "parameters `--model BASE --adapter ADAPTER` gives, bit for bit, when stored as "
                                    "float32.")
    m.add_argument("base", type=O.model_ref, help=O.MODEL_HELP)
    m.add_argument("adapter", type=O.adapter_dir, help="peft LoRA adapter folder (RUN/adapter from `mwm train acc`)")
    m.add_argument("out", type=O.new_file, help="world model file to write (.safetensors)")
    m.add_argument("--storage", choices=STORAGE, default="float32",
                   help="dtype the parameters are stored in (float16 halves the file; the weights are then rounded)")
    m.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    m.set_defaults(func=run_merge)

    i = msub.add_parser("info", help="print a model's architecture, tokenizer, dataset spec, training config and sha256",
                        description="Load a world model (checking its checksum and shapes) and print its CDiT config "
                                    "and parameter count, tokenizer, dataset spec, the training config and step "
                                    "recorded in the file, the adapters merged into it, and the sha256 of each file.")
    i.add_argument("model", type=O.model_ref, help=O.MODEL_HELP)
    O.add_adapter_arg(i)
    i.add_argument("--json", action="store_true", help="print one JSON object instead of YAML")
    i.set_defaults(func=run_info)


def run_merge(a) -> int:
    from mwmjax.errors import MWMError
    from mwmjax.model import load_model, save_model
    from mwmjax.weights import sha256_file

    out = Path(a.out)
    if out.exists() and not a.overwrite:
        raise MWMError(f"{out} exists; pass --overwrite to replace it, or another OUT")
    wm, extra = load_model(a.base, adapter=a.adapter)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(out, wm, extra=extra, storage=a.storage)
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, sha256 {sha256_file(out)})")
    return 0


def model_info(ref) -> dict:
    """What `mwm model info` prints for a resolved ModelRef: the base file's contents and
    checksum, and each adapter's settings and checksum (checked to fit the base)."""
    from mwmjax import config, nn
    from mwmjax.errors import read_json_object
    from mwmjax.model import load_model, merge_adapter
    from mwmjax.weights import sha256_file

    wm, extra = load_model(ref.base)
    adapters = []
    for d in ref.adapters:
        merge_adapter(wm, d)  # fits the base, or an MWMError saying why not
        pc = read_json_object(d / "adapter_config.json", "a peft adapter config")
        w = d / "adapter_model.safetensors"
        adapters.append({"folder": str(d), "r": pc.get("r"), "alpha": pc.get("lora_alpha"),
                         "target_modules": pc.get("target_modules"), "sha256": sha256_file(w),
                         "bytes": w.stat().st_size})
    return {
        "model": ref.text, "file": str(ref.base), "bytes": ref.base.stat().st_size, "sha256": sha256_file(ref.base),
        "adapters": adapters,
        "architecture": {"cdit": wm.cfg.to_dict(), "parameters": nn.num_params(wm.params)},
        "tokenizer": {**wm.tok_cfg.to_dict(), "parameters": nn.num_params(wm.tok_params or {})},
        "dataset_spec": config.to_dict(wm.spec),
        "training": {"stage": extra.get("stage"), "step": extra.get("step"), "config": extra.get("config"),
                     "merged_adapters": extra.get("adapters", [])},
    }


def run_info(a) -> int:
    import yaml

    from mwmjax import shipped

    info = model_info(shipped.resolve(a.model, a.adapter or ()))
    if a.json:
        print(json.dumps(info, indent=1))
    else:
        yaml.safe_dump(info, sys.stdout, sort_keys=False, width=120)
    return 0
