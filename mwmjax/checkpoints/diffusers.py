"""diffusers' AutoencoderKL folders (`config.json` + `diffusion_pytorch_model.safetensors` or
`.bin`) <-> `mwmjax.vae`'s parameter tree, both ways through one key table.

`vae.init_vae` describes the tree once; the table derives each leaf's diffusers name from its
path by renaming segments (`SEGMENTS`), and its layout from its rank: a conv kernel is HWIO
here and (out, in, kh, kw) in torch, a Linear kernel (in, out) here and (out, in) in torch.
Loading and saving both read the table, so a name can only be mapped one way.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax.checkpoints.tensors import load_safetensors, save_safetensors
from mwmjax.checkpoints.torch_load import flatten_state_dict, load_torch
from mwmjax.errors import MWMError, read_json_object
from mwmjax.files import write_json
from mwmjax.vae import VAEConfig, init_vae

WEIGHT_FILES = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin")

# A path segment of the tree -> its diffusers name; a segment not listed keeps its name.
SEGMENTS = {
    "mid": "mid_block",
    "attention": "attentions.0",
    "to_out": "to_out.0",
    "downsample": "downsamplers.0.conv",
    "upsample": "upsamplers.0.conv",
    "norm_out": "conv_norm_out",
    "kernel": "weight",
    "scale": "weight",
}
# diffusers renamed the mid-block attention's projections; older uploads (sd-vae-ft-ema among
# them) still carry the old names, which are read (never written).
OLD_NAMES = {"to_q": "query", "to_k": "key", "to_v": "value", "to_out.0": "proj_attn"}


def diffusers_name(path) -> str:
    """The diffusers name of the leaf at a key path of the tree:
    ("encoder", "mid", "attention", "to_out", "kernel") -> "encoder.mid_block.attentions.0.to_out.0.weight"."""
    names = [str(getattr(k, "key", getattr(k, "idx", k))) for k in path]
    return ".".join(SEGMENTS.get(n, n) for n in names)


def _old_name(name: str) -> str | None:
    """The pre-rename spelling of a mid-block attention projection's name, else None."""
    head, sep, rest = name.partition(".attentions.0.")
    proj, _, leaf = rest.rpartition(".")
    return f"{head}{sep}{OLD_NAMES[proj]}.{leaf}" if sep and proj in OLD_NAMES else None


@functools.lru_cache(maxsize=8)
def key_table(cfg: VAEConfig) -> tuple[tuple[tuple[str, tuple], ...], jax.tree_util.PyTreeDef]:
    """((diffusers name, shape here) for each leaf of `init_vae(cfg)` in leaf order, the tree's
    structure). Cached: tracing init is most of a small VAE's load time."""
    want = jax.eval_shape(lambda: init_vae(jax.random.PRNGKey(0), cfg))
    leaves, treedef = jax.tree_util.tree_flatten_with_path(want)
    return tuple((diffusers_name(path), tuple(w.shape)) for path, w in leaves), treedef


def _torch_shape(shape: tuple) -> tuple:
    if len(shape) == 4:  # HWIO -> (out, in, kh, kw)
        return (shape[3], shape[2], shape[0], shape[1])
    return shape[::-1] if len(shape) == 2 else shape


def _to_torch(w) -> np.ndarray:
    w = np.asarray(w, np.float32)
    if w.ndim == 4:
        return np.ascontiguousarray(np.transpose(w, (3, 2, 0, 1)))
    return np.ascontiguousarray(w.T) if w.ndim == 2 else w


def _from_torch(w: np.ndarray) -> np.ndarray:
    if w.ndim == 4:
        return np.ascontiguousarray(np.transpose(w, (2, 3, 1, 0)))
    return np.ascontiguousarray(w.T) if w.ndim == 2 else w


def _lacks(source: str, name: str) -> MWMError:
    return MWMError(f"VAE weights {source} lack {name!r}: the file does not match its config.json "
                    "(point at the diffusers folder the weights came from)")


def from_diffusers_state_dict(sd: dict, cfg: VAEConfig, source: str = "state dict") -> dict:
    """A diffusers AutoencoderKL state dict (torch names and layouts) -> `mwmjax.vae`'s parameter
    tree, float32. Raises MWMError on a missing or unexpected key, or a shape that does not fit `cfg`."""
    # Tracing init takes time in proportion to the block and layer counts: first check that the
    # file holds the deepest encoder layer the config names.
    deepest = f"encoder.down_blocks.{len(cfg.block_out_channels) - 1}.resnets.{cfg.layers_per_block - 1}.conv1.weight"
    if deepest not in sd:
        raise _lacks(source, deepest)
    table, treedef = key_table(cfg)
    sd, leaves = dict(sd), []
    for name, shape in table:
        key = name if name in sd else _old_name(name) or name
        if key not in sd:
            raise _lacks(source, name)
        w = np.asarray(sd.pop(key), dtype=np.float32)
        if len(shape) == 2 and w.ndim == 4 and w.shape[2:] == (1, 1):
            w = w[:, :, 0, 0]  # the original LDM checkpoints store the attention projections as 1×1 convs
        if w.shape != _torch_shape(shape):
            raise MWMError(f"VAE weights {source}: {key} has shape {w.shape}, the config.json implies "
                           f"{_torch_shape(shape)}")
        leaves.append(_from_torch(w))
    if sd:
        extra = sorted(sd)
        raise MWMError(f"VAE weights {source} have {len(extra)} keys its config.json does not explain, e.g. {extra[0]!r}")
    return jax.tree_util.tree_unflatten(treedef, leaves)


def to_diffusers_state_dict(params: dict) -> dict[str, np.ndarray]:
    """`mwmjax.vae`'s parameter tree -> a diffusers AutoencoderKL state dict (current names, torch
    layouts, float32): the inverse of `from_diffusers_state_dict`."""
    return {diffusers_name(path): _to_torch(w) for path, w in jax.tree_util.tree_flatten_with_path(params)[0]}


def diffusers_config(cfg: VAEConfig, sample_size: int) -> dict:
    """The `config.json` diffusers writes for an AutoencoderKL of this architecture."""
    n = len(cfg.block_out_channels)
    return {"_class_name": "AutoencoderKL", "_diffusers_version": "0.30.0", "act_fn": "silu",
            "block_out_channels": list(cfg.block_out_channels), "down_block_types": ["DownEncoderBlock2D"] * n,
            "force_upcast": True, "in_channels": cfg.in_channels, "latent_channels": cfg.latent_channels,
            "latents_mean": None, "latents_std": None, "layers_per_block": cfg.layers_per_block,
            "mid_block_add_attention": cfg.mid_block_add_attention, "norm_num_groups": cfg.norm_num_groups,
            "out_channels": cfg.out_channels, "sample_size": int(sample_size), "scaling_factor": cfg.scaling_factor,
            "shift_factor": cfg.shift_factor, "up_block_types": ["UpDecoderBlock2D"] * n,
            "use_post_quant_conv": cfg.use_post_quant_conv, "use_quant_conv": cfg.use_quant_conv}


def find_vae_files(dir_or_file: str | Path) -> tuple[Path, Path]:
    """(config.json, weights file) for a diffusers VAE folder, a full pipeline folder (its `vae/`),
    or a weights file with config.json beside it."""
    p = Path(dir_or_file).expanduser()
    if not p.exists():
        raise MWMError(f"VAE path {p} does not exist (point at a diffusers AutoencoderKL folder, "
                       "e.g. a download of stabilityai/sd-vae-ft-ema)")
    if p.is_dir():
        if not (p / "config.json").exists() and (p / "vae" / "config.json").exists():
            p = p / "vae"
        folder, weights = p, None
        for name in WEIGHT_FILES:
            if (p / name).exists():
                weights = p / name
                break
        if weights is None:
            raise MWMError(f"VAE folder {p} has neither {' nor '.join(WEIGHT_FILES)}")
    else:
        folder, weights = p.parent, p
    config = folder / "config.json"
    if not config.exists():
        raise MWMError(f"VAE weights {weights} have no config.json beside them (download the diffusers folder's config.json too)")
    return config, weights


def _read_state_dict(path: Path, strict: bool) -> dict:
    if path.suffix == ".safetensors":
        return load_safetensors(path)
    return flatten_state_dict(load_torch(path, strict=strict))


def load_vae(dir_or_file: str | Path, strict: bool = True) -> tuple[dict, VAEConfig]:
    """Load a diffusers AutoencoderKL (e.g. stabilityai/sd-vae-ft-ema) -> (params, cfg), float32.
    strict: refuse a `.bin` whose pickle names a global outside `load_torch`'s allow-list."""
    config, weights = find_vae_files(dir_or_file)
    d = read_json_object(config, "an AutoencoderKL config.json", label="VAE config ")
    try:
        cfg = VAEConfig.from_dict(d)
    except (ValueError, TypeError) as e:
        raise MWMError(f"VAE config {config} is not a valid AutoencoderKL config.json: {e}") from None
    params = from_diffusers_state_dict(_read_state_dict(weights, strict), cfg, str(weights))
    return jax.tree_util.tree_map(jnp.asarray, params), cfg


def save_vae(folder: str | Path, params: dict, cfg: VAEConfig, *, sample_size: int) -> Path:
    """Write a diffusers AutoencoderKL folder (config.json + diffusion_pytorch_model.safetensors),
    loadable by `load_vae` here and by diffusers' `AutoencoderKL.from_pretrained` in PyTorch.
    Each file is written atomically; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_safetensors(folder / WEIGHT_FILES[0], to_diffusers_state_dict(params), metadata={"format": "pt"})
    write_json(folder / "config.json", diffusers_config(cfg, sample_size))
    return folder
