"""A world model as one value: CDiT parameters + config, tokenizer + config, and the sampler that
turns (context latents, action, relative time) into the next latent.

`WorldModel` is a registered dataclass pytree (params and tokenizer params are leaves; configs
and the dataset spec are static), so it can be passed straight into jitted functions. Saved as
one safetensors file (the project's own format, `checkpoints.save_tree`) with the configs and
the dataset spec in its JSON metadata.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit, config, nn
from mwmjax import diffusion as D
from mwmjax.dataset_spec import DatasetSpec, load_dataset_spec
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError, damaged
from mwmjax.tokenizer import TokenizerConfig, tokenizer_decode, tokenizer_encode

FORMAT = "mwmjax-world-model-v1"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WorldModel:
    """params and tok_params are the pytree's leaves; the configs and the dataset spec (whose
    action bounds and CEM defaults the model's actions follow) are static. `spec` may be given
    as a dataset name or YAML path (`load_dataset_spec`)."""

    params: dict
    cfg: cdit.CDiTConfig = dataclasses.field(metadata=dict(static=True))
    tok_params: Any
    tok_cfg: TokenizerConfig = dataclasses.field(metadata=dict(static=True))
    spec: DatasetSpec = dataclasses.field(default="sim", metadata=dict(static=True))

    def __post_init__(self):
        if not isinstance(self.spec, DatasetSpec):
            object.__setattr__(self, "spec", load_dataset_spec(self.spec))

    @property
    def dataset(self) -> str:
        """The name of its dataset spec."""
        return self.spec.name

    def replace(self, **kw) -> WorldModel:
        """A copy with fields changed; `dataset=` (a spec name or YAML) sets `spec`."""
        if "dataset" in kw:
            kw["spec"] = kw.pop("dataset")
        return dataclasses.replace(self, **kw)

    # ------------------------------------------------------------------ maths
    def denoiser(self, x_cond, y, rel_t):
        """fn(x_t, t) for the diffusion samplers. x_cond (B, ctx, h, w, c), y (B, 3), rel_t (B,).
        A model with context-noise conditioning is told `cfg.context_noise_infer` (no noise is added)."""
        level = cdit.inference_noise(self.cfg)
        return lambda x, t: cdit.apply(self.params, self.cfg, x, t, y, x_cond, rel_t, level)

    def encode(self, images, key=None):
        """images (..., H, W, 3) in [-1, 1] -> latents (..., h, w, c)."""
        lead = images.shape[:-3]
        z = tokenizer_encode(self.tok_params, self.tok_cfg, images.reshape((-1,) + images.shape[-3:]), key)
        return z.reshape(lead + z.shape[1:])

    def decode(self, latents):
        """latents (..., h, w, c) -> images (..., H, W, 3) in [-1, 1] (unclipped)."""
        lead = latents.shape[:-3]
        x = tokenizer_decode(self.tok_params, self.tok_cfg, latents.reshape((-1,) + latents.shape[-3:]))
        return x.reshape(lead + x.shape[1:])

    def predict(self, x_cond, y, rel_t, key, sampler: SamplerConfig):
        """Sample the next latent. x_cond (B, ctx, h, w, c), y (B, 3), rel_t (B,) -> (B, h, w, c)."""
        s = sampler.schedule()
        shape = (x_cond.shape[0],) + x_cond.shape[2:]
        k0, k1 = jax.random.split(key)
        x_T = jax.random.normal(k0, shape, jnp.float32)
        noise = jax.random.normal(k1, (s.num_steps,) + shape) if sampler.noisy else None
        return D.sample(self.denoiser(x_cond, y, rel_t), s, x_T, kind=sampler.kind, eta=sampler.eta, noise=noise)


STORAGE_DTYPES = ("float32", "float16", "bfloat16")


def nonfinite_count(tree) -> int:
    """The number of NaN and ±Inf values in a pytree's floating-point leaves (numpy or JAX
    arrays; other leaves have none). A model with any cannot predict: every output is NaN."""
    n = 0
    for x in jax.tree_util.tree_leaves(tree):
        xp = jnp if isinstance(x, jax.Array) else np  # a file's numpy arrays are counted where they lie
        a = x if xp is jnp else np.asarray(x)
        if jnp.issubdtype(a.dtype, jnp.inexact):
            n += int(a.size - xp.count_nonzero(xp.isfinite(a)))
    return n


def save_model(path, wm: WorldModel, extra: dict | None = None, storage: str = "float32") -> None:
    """One safetensors file: {"params", "tok_params"} + JSON configs (atomic write). storage:
    the dtype the floating-point parameters are stored in ("float16" halves a shipped file;
    `load_model` always returns float32, so a model saved so computes with the rounded weights)."""
    from mwmjax import checkpoints

    if storage not in STORAGE_DTYPES:
        raise MWMError(f"save_model storage must be one of {STORAGE_DTYPES}, got {storage!r}")

    meta = {"format": FORMAT, "cdit": wm.cfg.to_dict(), "tokenizer": wm.tok_cfg.to_dict(), "dataset": wm.dataset,
            "dataset_spec": config.to_dict(wm.spec), "extra": extra or {}}
    tree = {"params": wm.params, "tok_params": wm.tok_params if wm.tok_params is not None else {}}
    tree = jax.tree_util.tree_map(lambda a: a.astype(storage) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)
    checkpoints.save_tree(path, tree, metadata=meta)


def load_model(ref, verify: bool = True, adapter=()) -> tuple[WorldModel, dict]:
    """-> (world model, the `extra` metadata its file was saved with). ref: a world model file,
    a shipped name ("world64:mwm", `mwmjax.shipped.MODELS`) or a resolved `shipped.ModelRef`;
    adapter: a peft adapter folder (or several) merged into it after any the name brings
    (`merge_adapter`), recorded in extra["adapters"]. verify: check the files' checksums
    (`checkpoints.load_tree`); the parameters are always checked against the config.
    Non-finite parameters (a run saved after it diverged) load, with a RuntimeWarning naming
    the file and how many values and arrays are NaN or Inf."""
    from mwmjax import shipped

    ref = shipped.resolve(ref, adapter)
    wm, extra = _load_file(ref.base, verify)
    for a in ref.adapters:
        wm = merge_adapter(wm, a, verify)
    if ref.adapters:
        extra = {**extra, "adapters": list(extra.get("adapters", [])) + [str(a.resolve()) for a in ref.adapters]}
    return wm, extra


def merge_adapter(wm: WorldModel, directory, verify: bool = True) -> WorldModel:
    """wm with the peft LoRA adapter in `directory` folded into its kernels (`lora.merge`)."""
    from mwmjax import lora, shipped
    from mwmjax.checkpoints.peft import load_peft

    adapters, cfg = load_peft(shipped.check_adapter(directory), wm.params, verify)
    return wm.replace(params=lora.merge(wm.params, adapters, cfg))


def _load_file(path: Path, verify: bool) -> tuple[WorldModel, dict]:
    from mwmjax import checkpoints

    tree, meta = checkpoints.load_tree(path, verify)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise MWMError(f"{path} is not an mwmjax world model (format {fmt!r:.60}); "
                       "NWM checkpoints load with mwmjax.checkpoints.load_nwm")
    missing = [k for k in ("cdit", "tokenizer") if k not in meta] + [k for k in ("params",) if k not in tree]
    if missing or not isinstance(tree, dict):
        raise damaged(path, f"a world model without {missing or 'its parameter tree'}")
    cfg = cdit.CDiTConfig.from_dict(meta["cdit"])
    want = jax.eval_shape(lambda: cdit.init(jax.random.PRNGKey(0), cfg))
    if jax.tree_util.tree_structure(tree["params"]) != jax.tree_util.tree_structure(want) or any(
            getattr(a, "shape", None) != w.shape for a, w in zip(jax.tree_util.tree_leaves(tree["params"]),
                                                                 jax.tree_util.tree_leaves(want))):
        raise damaged(path, f"its parameters do not have the shapes of the CDiT it records ({cfg})")
    counts = [nonfinite_count(a) for a in jax.tree_util.tree_leaves((tree["params"], tree.get("tok_params", {})))]
    if sum(counts):
        warnings.warn(f"{path}: {sum(counts)} parameter values, in {sum(c > 0 for c in counts)} of {len(counts)} arrays, "
                      "are not finite (NaN or Inf): every prediction of this model is NaN (was it saved after its "
                      "training diverged?)", RuntimeWarning, stacklevel=3)
    f32 = lambda a: jnp.asarray(a, jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else jnp.asarray(a)  # noqa: E731
    to_jnp = lambda t: jax.tree_util.tree_map(f32, t)  # noqa: E731  (float16/bfloat16 storage computes in float32)
    tok_params = to_jnp(tree.get("tok_params", {})) or None
    spec = config.from_dict(DatasetSpec, meta["dataset_spec"]) if "dataset_spec" in meta else meta.get("dataset", "sim")
    if not isinstance(spec, (DatasetSpec, str)):
        raise damaged(path, f"its dataset is {spec!r:.60}, not a name or a dataset spec")
    wm = WorldModel(to_jnp(tree["params"]), cfg, tok_params, TokenizerConfig.from_dict(meta["tokenizer"]), spec)
    extra = meta.get("extra", {})
    return wm, extra if isinstance(extra, dict) else {}


def stack_models(wms) -> WorldModel:
    """K world models of one architecture, tokenizer and dataset as one value whose params carry
    a leading model axis (K, ...) — e.g. a sweep's runs, evaluated together under `jax.vmap`
    (`mwmjax.evaluate.rollout.eval_rollout` of a sequence of models). Their tokenizer parameters must be equal."""
    wms = list(wms)
    if not wms:
        raise MWMError("stack_models needs at least one world model")
    first = wms[0]
    for i, wm in enumerate(wms[1:], 1):
        if (wm.cfg, wm.tok_cfg, wm.spec) != (first.cfg, first.tok_cfg, first.spec):
            raise MWMError(f"world model {i} differs from model 0 in its CDiT, tokenizer or dataset config; "
                           "only models of one architecture stack")
        a, b = jax.tree_util.tree_leaves(first.tok_params), jax.tree_util.tree_leaves(wm.tok_params)
        if len(a) != len(b) or not all(x.shape == y.shape and bool(jnp.array_equal(x, y)) for x, y in zip(a, b)):
            raise MWMError(f"world model {i} has other tokenizer weights than model 0; models that stack share one tokenizer")
    params = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[wm.params for wm in wms])
    return first.replace(params=params)


def describe(wm: WorldModel) -> str:
    return json.dumps({"cdit": wm.cfg.to_dict(), "tokenizer": wm.tok_cfg.to_dict(), "dataset": wm.dataset,
                       "params": nn.num_params(wm.params)})
