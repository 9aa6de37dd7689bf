"""The map between NWM's CDiT state_dict (torch names and layouts) and this package's pytree.

Linear weights are transposed ((out, in) -> (in, out)), the patch conv (h, C, p, p) becomes a
(p·p·C, h) matrix, `blocks.i.*` are stacked along a leading depth axis, bias_k/bias_v lose their
(1, 1, ·) axes. Both directions are exact (no arithmetic on the values).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from mwmjax import config
from mwmjax.cdit import PRESETS, CDiTConfig
from mwmjax.checkpoints.tensors import load_safetensors, save_safetensors
from mwmjax.checkpoints.torch_load import flatten_state_dict, load_torch
from mwmjax.errors import MWMError

_EMBEDDERS = {
    "t_embedder": ("t_embedder",),
    "time_embedder": ("time_embedder",),
    "y_embedder.x_emb": ("y_embedder", "x_emb"),
    "y_embedder.y_emb": ("y_embedder", "y_emb"),
    "y_embedder.angle_emb": ("y_embedder", "angle_emb"),
}
# block-local torch prefix -> path in a block's subtree (each a Linear: .weight/.bias)
_BLOCK_LINEARS = {
    "attn.qkv": ("attn", "qkv"),
    "attn.proj": ("attn", "proj"),
    "cttn.out_proj": ("cttn", "out_proj"),
    "adaLN_modulation.1": ("adaLN_modulation",),
    "mlp.fc1": ("mlp", "fc1"),
    "mlp.fc2": ("mlp", "fc2"),
}


def strip_prefix(sd: dict) -> dict:
    """Drop torch.compile's `_orig_mod.` and DDP's `module.` prefixes."""
    out = {}
    for k, v in sd.items():
        for pre in ("_orig_mod.", "module."):
            if k.startswith(pre):
                k = k[len(pre):]
        out[k] = v
    return out


def infer_config(sd: dict, num_heads: int | None = None, **overrides) -> CDiTConfig:
    """A CDiTConfig from the shapes of an NWM state_dict (heads from the preset table when the
    depth and width match one, else `num_heads`)."""
    for k, ndim in (("pos_embed", 3), ("x_embedder.proj.weight", 4), ("final_layer.linear.weight", 2),
                    ("blocks.0.mlp.fc1.weight", 2)):
        if k not in sd:
            raise MWMError(f"not an NWM CDiT state_dict: key {k!r} is missing")
        if np.ndim(sd[k]) != ndim or 0 in np.shape(sd[k]):
            raise MWMError(f"not an NWM CDiT state_dict: {k} has shape {np.shape(sd[k])}, not {ndim} non-zero axes")
    ctx1, n, h = sd["pos_embed"].shape
    _, c, p, _ = sd["x_embedder.proj.weight"].shape
    depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k)))
    out_c = sd["final_layer.linear.weight"].shape[0] // (p * p)
    heads = num_heads
    if heads is None:
        for preset in PRESETS.values():
            if preset["depth"] == depth and preset["hidden_size"] == h:
                heads = preset["num_heads"]
        if heads is None:
            raise MWMError(
                f"cannot infer num_heads for a CDiT of depth {depth} and width {h} (no preset matches): "
                "pass num_heads=..."
            )
    return config.from_dict(CDiTConfig, dict(
        input_size=int(math.isqrt(n)) * p,
        patch_size=p,
        in_channels=c,
        hidden_size=h,
        depth=depth,
        num_heads=heads,
        mlp_ratio=sd["blocks.0.mlp.fc1.weight"].shape[0] / h,
        context_size=ctx1 - 1,
        learn_sigma=out_c == 2 * c,
        **overrides,
    ), "the CDiT of an NWM state_dict")


def expected_keys(cfg: CDiTConfig) -> dict[str, tuple]:
    """Every NWM state_dict key of a CDiT with `cfg`, with its torch shape, in NWM's order."""
    h, p, c = cfg.hidden_size, cfg.patch_size, cfg.in_channels
    mh = int(h * cfg.mlp_ratio)
    keys = {"pos_embed": (cfg.context_size + 1, cfg.num_tokens, h), "x_embedder.proj.weight": (h, c, p, p),
            "x_embedder.proj.bias": (h,)}
    dims = {"t_embedder": h, "time_embedder": h, "y_embedder.x_emb": h // 3, "y_embedder.y_emb": h // 3,
            "y_embedder.angle_emb": h - 2 * (h // 3)}

    def embedder(name):
        d = dims[name]
        keys.update({f"{name}.mlp.0.weight": (d, 256), f"{name}.mlp.0.bias": (d,), f"{name}.mlp.2.weight": (d, d),
                     f"{name}.mlp.2.bias": (d,)})

    for name in ("t_embedder", "y_embedder.x_emb", "y_embedder.y_emb", "y_embedder.angle_emb"):
        embedder(name)
    shapes = {"attn.qkv": (3 * h, h), "attn.proj": (h, h), "cttn.out_proj": (h, h), "adaLN_modulation.1": (11 * h, h),
              "mlp.fc1": (mh, h), "mlp.fc2": (h, mh)}
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        for lin in ("attn.qkv", "attn.proj"):
            keys[b + lin + ".weight"], keys[b + lin + ".bias"] = shapes[lin], shapes[lin][:1]
        keys.update({b + "cttn.in_proj_weight": (3 * h, h), b + "cttn.in_proj_bias": (3 * h,),
                     b + "cttn.bias_k": (1, 1, h), b + "cttn.bias_v": (1, 1, h)})
        for lin in ("cttn.out_proj", "adaLN_modulation.1", "mlp.fc1", "mlp.fc2"):
            keys[b + lin + ".weight"], keys[b + lin + ".bias"] = shapes[lin], shapes[lin][:1]
    keys.update({"final_layer.linear.weight": (p * p * cfg.out_channels, h),
                 "final_layer.linear.bias": (p * p * cfg.out_channels,),
                 "final_layer.adaLN_modulation.1.weight": (2 * h, h), "final_layer.adaLN_modulation.1.bias": (2 * h,)})
    embedder("time_embedder")  # NWM registers it after the final layer
    return keys


def check_keys(sd: dict, cfg: CDiTConfig) -> None:
    """Raise MWMError naming every missing, unexpected or mis-shaped key."""
    want = expected_keys(cfg)
    missing = [k for k in want if k not in sd]
    unexpected = [k for k in sd if k not in want]
    bad = [f"{k}: {tuple(sd[k].shape)} != {want[k]}" for k in want if k in sd and tuple(sd[k].shape) != want[k]]
    if missing or unexpected or bad:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:8]}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
        if bad:
            parts.append(f"wrong shapes {bad[:8]}")
        raise MWMError("NWM state_dict does not fit the CDiT config: " + "; ".join(parts))


def _lin(sd, prefix):
    return {"kernel": np.ascontiguousarray(sd[prefix + ".weight"].T), "bias": np.asarray(sd[prefix + ".bias"])}


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


def to_params(sd: dict, cfg: CDiTConfig) -> dict:
    """NWM state_dict (numpy, torch layouts) -> pytree of float32 numpy arrays."""
    sd = {k: np.asarray(v, np.float32) for k, v in sd.items()}
    check_keys(sd, cfg)
    h, p, c = cfg.hidden_size, cfg.patch_size, cfg.in_channels
    params = {
        "pos_embed": sd["pos_embed"],
        "x_embedder": {
            "kernel": np.ascontiguousarray(sd["x_embedder.proj.weight"].transpose(2, 3, 1, 0).reshape(p * p * c, h)),
            "bias": sd["x_embedder.proj.bias"],
        },
        "final_layer": {
            "adaLN_modulation": _lin(sd, "final_layer.adaLN_modulation.1"),
            "linear": _lin(sd, "final_layer.linear"),
        },
    }
    for name, path in _EMBEDDERS.items():
        _set(params, path, {"fc1": _lin(sd, f"{name}.mlp.0"), "fc2": _lin(sd, f"{name}.mlp.2")})
    blocks = []
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        blk = {}
        for tname, path in _BLOCK_LINEARS.items():
            _set(blk, path, _lin(sd, b + tname))
        blk["cttn"]["in_proj"] = {"kernel": np.ascontiguousarray(sd[b + "cttn.in_proj_weight"].T),
                                  "bias": sd[b + "cttn.in_proj_bias"]}
        blk["cttn"]["bias_k"] = sd[b + "cttn.bias_k"].reshape(h)
        blk["cttn"]["bias_v"] = sd[b + "cttn.bias_v"].reshape(h)
        blocks.append(blk)
    import jax

    params["blocks"] = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *blocks)
    return params


def from_params(params: dict, cfg: CDiTConfig) -> dict[str, np.ndarray]:
    """Pytree -> NWM state_dict (numpy float32, torch layouts, NWM key order)."""
    import jax

    params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), params)
    h, p, c = cfg.hidden_size, cfg.patch_size, cfg.in_channels
    flat: dict[str, np.ndarray] = {
        "pos_embed": params["pos_embed"],
        "x_embedder.proj.weight": params["x_embedder"]["kernel"].reshape(p, p, c, h).transpose(3, 2, 0, 1),
        "x_embedder.proj.bias": params["x_embedder"]["bias"],
    }

    def put_lin(prefix, lin):
        flat[prefix + ".weight"] = lin["kernel"].T
        flat[prefix + ".bias"] = lin["bias"]

    for name, path in _EMBEDDERS.items():
        node = params
        for q in path:
            node = node[q]
        put_lin(f"{name}.mlp.0", node["fc1"])
        put_lin(f"{name}.mlp.2", node["fc2"])
    for i in range(cfg.depth):
        blk = jax.tree_util.tree_map(lambda a, i=i: a[i], params["blocks"])
        b = f"blocks.{i}."
        for tname, path in _BLOCK_LINEARS.items():
            node = blk
            for q in path:
                node = node[q]
            put_lin(b + tname, node)
        flat[b + "cttn.in_proj_weight"] = blk["cttn"]["in_proj"]["kernel"].T
        flat[b + "cttn.in_proj_bias"] = blk["cttn"]["in_proj"]["bias"]
        flat[b + "cttn.bias_k"] = blk["cttn"]["bias_k"].reshape(1, 1, h)
        flat[b + "cttn.bias_v"] = blk["cttn"]["bias_v"].reshape(1, 1, h)
    put_lin("final_layer.linear", params["final_layer"]["linear"])
    put_lin("final_layer.adaLN_modulation.1", params["final_layer"]["adaLN_modulation"])
    order = list(expected_keys(cfg))
    return {k: np.ascontiguousarray(flat[k]) for k in order}


def load_nwm(path, which: str = "ema", num_heads: int | None = None, *, strict: bool = True, verify: bool = True,
             **overrides):
    """Load an NWM CDiT checkpoint -> (params, cfg) without torch.

    `path`: NWM's training checkpoint (`.pth.tar` dict with "model"/"ema"), a bare state_dict
    `.pth`, or a `.safetensors` written by `save_nwm`. `which` picks "ema" or "model" in a training
    checkpoint. Only that sub-dict's tensors are read from disk. strict (the default, as the CLI
    loads it): refuse a pickle naming any global outside `load_torch`'s allow-list; verify: check
    the zip records' CRC-32 and a .safetensors file's checksum.
    """
    path = Path(path)
    if not path.exists():
        raise MWMError(f"NWM checkpoint {path} does not exist")
    if which not in ("ema", "model"):
        raise MWMError(f"which must be 'ema' or 'model', got {which!r}")
    if path.suffix == ".safetensors":
        sd = load_safetensors(path, verify)
    else:
        obj = load_torch(path, select=lambda top: top in (which,) or top not in ("model", "ema", "opt"),
                         strict=strict, verify=verify)
        if isinstance(obj, dict) and which in obj:
            sd = obj[which]
        elif isinstance(obj, dict) and "pos_embed" in strip_prefix(flatten_state_dict(obj)):
            sd = obj
        else:
            keys = [str(k) for k in list(obj)[:8]] if isinstance(obj, dict) else type(obj).__name__
            raise MWMError(f"{path} holds no {which!r} state_dict (keys: {keys})")
        sd = flatten_state_dict(sd)
    sd = strip_prefix(sd)
    cfg = infer_config(sd, num_heads=num_heads, **overrides)
    return to_params(sd, cfg), cfg


def save_nwm(path, params: dict, cfg: CDiTConfig) -> None:
    """Write params as a safetensors state_dict with NWM's key names and torch layouts, so
    `model.load_state_dict(safetensors.torch.load_file(path))` works in NWM's PyTorch code."""
    save_safetensors(path, from_params(params, cfg), metadata={"format": "pt", "cdit_config": json.dumps(cfg.to_dict())})


def linear_module_names(params: dict) -> dict[str, list[str]]:
    """Every Linear of a CDiT pytree: its "."-joined path -> the torch module name(s) it holds
    (one per block for the stacked block Linears). The cross-attention in-projection is not a
    torch Linear module and is not listed."""
    depth = params["blocks"]["attn"]["qkv"]["kernel"].shape[0]
    out = {}
    for name, path in _EMBEDDERS.items():
        out[".".join(path + ("fc1",))] = [f"{name}.mlp.0"]
        out[".".join(path + ("fc2",))] = [f"{name}.mlp.2"]
    for tname, path in _BLOCK_LINEARS.items():
        out[".".join(("blocks",) + path)] = [f"blocks.{i}.{tname}" for i in range(depth)]
    out["final_layer.linear"] = ["final_layer.linear"]
    out["final_layer.adaLN_modulation"] = ["final_layer.adaLN_modulation.1"]
    return out
