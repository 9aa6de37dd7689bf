"""Run configs (YAML) and the objects they describe: model, tokenizer, datasets, sample builders.

A run config is a plain dict with sections `model`, `init`, `tokenizer`, `data`, `train` (Stage I)
or `acc` + `lora` (Stage II), `log`, `seed`. `experiments/configs/*.yaml` hold the paper's
settings and small CPU variants; `load_config` fills defaults so that the saved config (part of
every checkpoint) is complete.
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from mwmjax import cdit
from mwmjax.errors import MWMError

DEFAULTS = {
    "seed": 0,
    "model": {"preset": None, "context_size": 4, "dtype": "float32"},
    "init": None,
    "tokenizer": {"kind": "pixel", "space_to_depth": 1, "pool": 1, "scale": 1.0, "path": None},
    "data": {"source": "nwm", "root": None, "split": "train", "dataset": "scand", "image_size": 224, "goals_per_obs": 4,
             "num_workers": 2, "on_bad": "skip", "num_future": 8, "window": 16,
             "min_goal_offset": -64, "max_goal_offset": 64, "len_traj_pred": 64,
             "sim": {"seed": 0, "world_seed": None, "num_traj": 32, "traj_len": 96}},
    "train": {"batch_size": 12, "steps": 1000, "lr": 6e-5, "weight_decay": 0.0, "clip_norm": 10.0, "warmup": 0,
              "lr_schedule": "constant", "ema_decay": 0.9999, "devices": 1, "fsdp": False},
    "acc": {"batch_size": 2, "steps": 1500, "lr": 2e-4, "weight_decay": 0.0, "clip_norm": 10.0, "train_steps": 5,
            "context_state": "ic", "loss": "lpips", "devices": 1},
    "lora": {"r": 64, "alpha": 16.0, "dropout": 0.1, "target_modules": ["adaLN_modulation.1"]},
    "lpips": {"net": "alex", "path": None, "lin_path": None},
    "log": {"every": 10, "sample_every": 0, "ckpt_every": 100, "eval_every": 0, "sample_steps": 5},
}


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if k not in base and base:
            raise MWMError(f"unknown config key {where}{k!r}; known: {sorted(base)}")
        if isinstance(base.get(k), dict) and isinstance(v, dict) and base.get(k):
            out[k] = _merge(base[k], v, f"{where}{k}.")
        else:
            out[k] = v
    return out


def load_config(path_or_dict) -> dict:
    """Read a YAML run config (or take a dict) and fill every default."""
    if isinstance(path_or_dict, dict):
        raw = path_or_dict
    else:
        path = Path(path_or_dict)
        if not path.exists():
            raise MWMError(f"config {path} does not exist (see experiments/configs/)")
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise MWMError(f"config {path} is not valid YAML: {e}") from None
    raw = dict(raw)
    raw.pop("stage", None)
    model_over = raw.pop("model", {}) or {}
    cfg = _merge({k: v for k, v in DEFAULTS.items() if k != "model"}, raw)
    cfg["model"] = {**DEFAULTS["model"], **model_over}  # free-form CDiTConfig fields
    return cfg


def model_config(cfg: dict) -> cdit.CDiTConfig:
    m = dict(cfg["model"])
    preset = m.pop("preset", None)
    try:
        return cdit.CDiTConfig.preset(preset, **m) if preset else cdit.CDiTConfig(**m)
    except (TypeError, ValueError) as e:
        raise MWMError(f"model config {cfg['model']} is invalid: {e}") from None


def tokenizer(cfg: dict):
    """-> (tok_params, TokenizerConfig)."""
    from mwmjax import tokenizer as T

    t = cfg["tokenizer"]
    if t["kind"] == "vae":
        if not t.get("path"):
            raise MWMError("tokenizer.kind 'vae' needs tokenizer.path: a diffusers AutoencoderKL folder (e.g. sd-vae-ft-ema)")
        return T.vae_tokenizer(t["path"])
    if t["kind"] == "pixel":
        return None, T.pixel_tokenizer(space_to_depth=t["space_to_depth"], pool=t["pool"], scale=t["scale"])
    raise MWMError(f"tokenizer.kind must be 'vae' or 'pixel', got {t['kind']!r}")


def dataset(cfg: dict, split: str | None = None):
    """-> (TrajectoryDataset, DatasetSpec) for data.source "nwm" (a folder) or "sim" (built-in world)."""
    from mwmjax.data import ArrayDataset, NWMFolderDataset, load_dataset_spec

    d = cfg["data"]
    split = split or d["split"]
    if d["source"] == "nwm":
        if not d.get("root"):
            raise MWMError("data.source 'nwm' needs data.root: an NWM-format dataset folder (see `mwm data ingest`)")
        spec = load_dataset_spec(d["dataset"])
        return NWMFolderDataset(d["root"], split, spec, image_size=d["image_size"], on_bad=d["on_bad"]), spec
    if d["source"] == "sim":
        from mwmjax.sim.synth import synth_arrays

        s = d["sim"]
        # test trajectories come from a different operator seed in the same world
        seed = s["seed"] + (0 if split == "train" else 10_000)
        world_seed = s["world_seed"] if s["world_seed"] is not None else s["seed"]
        n = s["num_traj"] if split == "train" else max(4, s["num_traj"] // 4)
        frames, poses = synth_arrays(seed, n, s["traj_len"], d["image_size"], world_seed=world_seed)
        return ArrayDataset(frames, poses, on_bad=d["on_bad"]), load_dataset_spec("sim")
    raise MWMError(f"data.source must be 'nwm' or 'sim', got {d['source']!r}")
