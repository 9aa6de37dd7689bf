"""The training stages of a run config, each built as a `mwmjax.train.stage.Stage` from the run
config: its data, initial state, update, sample grids and the outputs it writes at the end.

A builder reads the sections its stage needs and hands each helper its own section. The
registry `mwmjax.train.stages.STAGES` names each stage's builder.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import cdit, config, distributed
from mwmjax.checkpoints.peft import save_peft
from mwmjax.data import AccSamples, FrameSamples, Stage1Samples
from mwmjax.data.latents import RENAME, cached_latents, encode_dataset, latent_batch
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.files import write_json
from mwmjax.model import WorldModel, load_model, save_model
from mwmjax.tokenizer import TokenizerConfig, resolve_tokenizer, tokenizer_encode
from mwmjax.train import acc, stage1
from mwmjax.train.config import DataConfig, InitConfig, RunConfig, dataset
from mwmjax.train.stage import Stage, identity


def grid_rows(wm: WorldModel, obs, actions, rel_t, truth, key, steps: int, n: int = 4):
    """Rows of context | DDIM-`steps` prediction | truth for the first n samples of a batch."""
    n = min(n, obs.shape[0])
    ctx = wm.encode(jnp.asarray(obs[:n]))
    pred = wm.decode(wm.predict(ctx, jnp.asarray(actions[:n]), jnp.asarray(rel_t[:n]), key, SamplerConfig("ddim", steps)))
    return [[*np.asarray(obs[i]), np.asarray(pred[i]), np.asarray(truth[i])] for i in range(n)]


def _model_grid(world_model: Callable, truth_key: str, steps: int) -> Callable:
    """Sample grids of a world model: context | DDIM-`steps` prediction | truth (a pre-encoded
    batch, with `*_latents` fields, is decoded for the picture)."""
    def grid(state, hb, step):
        wm = world_model(state)

        def images(key):
            if key in hb:
                return np.asarray(hb[key][:4])
            return np.asarray(wm.decode(jnp.asarray(hb[RENAME[key]][:4])))

        return grid_rows(wm, images("obs"), np.asarray(hb["actions"][:, 0]), np.asarray(hb["rel_t"][:, 0]),
                         images(truth_key)[:, 0], jax.random.PRNGKey(step), steps)
    return grid


def same_architecture(found: cdit.CDiTConfig, wanted: cdit.CDiTConfig) -> bool:
    """Whether the weights of `found` fit `wanted` (the compute dtype apart)."""
    return found.to_dict() | {"dtype": wanted.dtype} == wanted.to_dict()


def initial_params(init: InitConfig, model_cfg: cdit.CDiTConfig, key):
    """The CDiT's starting parameters: NWM's checkpoint, an earlier run's world model or fresh ones from key."""
    if init.nwm:
        from mwmjax.checkpoints.nwm import load_nwm

        params, loaded = load_nwm(init.nwm, which=init.which, num_heads=model_cfg.num_heads)
        if not same_architecture(loaded, model_cfg):
            raise MWMError(f"NWM checkpoint {init.nwm} is a {loaded} but the config asks for {model_cfg}")
        return params
    if init.world_model:
        wm, _ = load_model(init.world_model)
        if not same_architecture(wm.cfg, model_cfg):
            raise MWMError(f"init.world_model {init.world_model} is a {wm.cfg} but the config's model section asks for "
                           f"{model_cfg}: set the model section to the one it was trained with")
        return wm.params
    return cdit.init(key, model_cfg)


def latent_cache(data: DataConfig, ds, tok_params, tok_cfg: TokenizerConfig, log=print):
    """-> (dataset, prepare): ds pre-encoded through the tokenizer into data.latents (reused while
    the tokenizer, its weights and the data settings are unchanged) and the host-batch map that
    names its fields, or ds itself when no cache is configured."""
    if not data.latents:
        return ds, identity
    # the weights by their contents: a tokenizer embedded in a model file keeps the folder it was
    # trained from in vae_path, which need not exist where the model is used
    tag = {"tokenizer": config.to_dict(tok_cfg), "weights": tree_digest(tok_params) if tok_params is not None else None,
           "data": {k: v for k, v in config.to_dict(data).items() if k not in ("latents", "num_workers")}}
    enc = jax.jit(lambda x: tokenizer_encode(tok_params, tok_cfg, x))
    # every process encodes (on its own devices) and process 0 writes the cache
    lds = cached_latents(data.latents, tag, lambda: encode_dataset(ds, lambda x: enc(jnp.asarray(x))), log=log,
                         save=distributed.is_writer())
    return lds, latent_batch


def tree_digest(tree) -> str:
    """sha256 of a parameter tree's leaves (their paths, dtypes, shapes and bytes, in path order)."""
    h = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(tree), key=lambda kv: jax.tree_util.keystr(kv[0])):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _model_file(run_dir, wm: WorldModel, stage: str, step: int, record: dict) -> dict:
    path = Path(run_dir) / "model.safetensors"
    save_model(path, wm, extra={"stage": stage, "step": step, "config": record})
    return {"model": str(path)}


def stage1_stage(cfg: RunConfig) -> Stage:
    """Stage I: teacher-forced diffusion pretraining of the CDiT (mwmjax.train.stage1)."""
    model_cfg, t, d = cfg.model, cfg.train, cfg.data
    tok_params, tok_cfg = resolve_tokenizer(cfg.tokenizer)
    ds, spec = dataset(cfg.data, "train")
    ds, prepare = latent_cache(d, ds, tok_params, tok_cfg)
    builder = Stage1Samples(spec, context_size=model_cfg.context_size, goals_per_obs=d.goals_per_obs,
                            min_goal_offset=d.min_goal_offset, max_goal_offset=d.max_goal_offset,
                            len_traj_pred=d.len_traj_pred)

    def wm_of(st):
        return WorldModel(st["ema"], model_cfg, tok_params, tok_cfg, spec)

    def finish(section, record, state, run_dir, step):
        return _model_file(run_dir, wm_of({"ema": jax.device_get(state["ema"])}), "stage1", step, record)

    def fresh(key):
        return stage1.init_state(initial_params(cfg.init, model_cfg, jax.random.fold_in(key, 1_000_003)))

    steps = cfg.log.sample_steps
    return Stage("stage1", ds, builder, t.batch_size, t.steps, stage1.train_step, stage1.Stage1Setup(model_cfg, tok_cfg, t),
                 tok_params, fresh, _model_grid(wm_of, "goals", steps), finish, prepare=prepare, world_model=wm_of,
                 caption=f"a row per sample: its context frames | EMA prediction (DDIM {steps}) | truth",
                 devices=t.devices, fsdp=t.fsdp)


def base_model(init: InitConfig, model_cfg: cdit.CDiTConfig, tok_cfg: TokenizerConfig, dataset_name: str) -> WorldModel:
    """The world model ACC post-trains: an earlier run's, or NWM's checkpoint with the tokenizer."""
    if init.world_model:
        return load_model(init.world_model)[0]
    if init.nwm:
        tok_params, tok = resolve_tokenizer(tok_cfg)
        return WorldModel(initial_params(init, model_cfg, None), model_cfg, tok_params, tok, dataset_name)
    raise MWMError("ACC post-training needs a base model: init: {world_model: runs/stage1/model.safetensors} "
                   "or init: {nwm: PATH_TO_NWM_CHECKPOINT} (+ tokenizer)")


def _lpips_for(a: acc.ACCConfig, weights):
    """-> (LPIPS params, LPIPSConfig): the loss network when a.loss is "lpips", else no params."""
    from mwmjax.lpips import LPIPSConfig, canonical_net

    if a.loss != "lpips":
        return None, LPIPSConfig(canonical_net(weights.net))
    return weights.load()


def _rename_deltas(hb: dict) -> dict:
    hb = dict(hb)
    hb["actions"] = hb.pop("deltas")
    return hb


def acc_stage(cfg: RunConfig) -> Stage:
    """Stage II: ACC + ICSD post-training of LoRA adapters on a frozen base model (mwmjax.train.acc)."""
    base = base_model(cfg.init, cfg.model, cfg.tokenizer, cfg.data.dataset)
    a, d = cfg.acc, cfg.data
    ds, spec = dataset(cfg.data, "train")
    ds, to_latents = latent_cache(d, ds, base.tok_params, base.tok_cfg)
    lpips_params, lpips_cfg = _lpips_for(a, cfg.lpips)
    builder = AccSamples(spec, context_size=base.cfg.context_size, num_future=d.num_future, window=d.window, gap=d.gap,
                         actions=d.acc_actions)

    def wm_of(st):
        return base.replace(params=acc.merged_params(base.params, st["lora"], a))

    def finish(section, record, state, run_dir, step):
        adapters = jax.device_get(state["lora"])
        save_peft(Path(run_dir) / "adapter", adapters, section.lora, base.params)
        merged = base.replace(params=jax.device_get(acc.merged_params(base.params, adapters, section)))
        return _model_file(run_dir, merged, "acc", step, record)

    return Stage("acc", ds, builder, a.batch_size, a.steps, acc.acc_step, acc.ACCSetup(base.cfg, base.tok_cfg, a, lpips_cfg),
                 acc.Frozen(base.params, base.tok_params, lpips_params),
                 lambda key: acc.init_state(jax.random.fold_in(key, 7), base.params, a),
                 _model_grid(wm_of, "targets", a.train_steps), finish, prepare=lambda hb: _rename_deltas(to_latents(hb)),
                 world_model=wm_of, devices=a.devices,
                 caption=f"a row per sample: its context frames | prediction with the adapters (DDIM {a.train_steps}) | truth")


def _frames(ds, n: int, seed: int) -> np.ndarray:
    """n frames (n, H, W, 3) drawn without replacement (all if fewer) from every trajectory of ds."""
    rows = FrameSamples().index(ds)
    pick = np.random.default_rng(seed).permutation(len(rows))[:n]
    return np.stack([ds.frames(int(i), np.array([int(t)]))[0] for i, t in rows[np.sort(pick), :2]]).astype(np.float32)


def vae_stage(cfg: RunConfig) -> Stage:
    """The SD-VAE-architecture tokenizer (mwmjax.train.vae) on the data's frames. At the end its
    latent shift and scale are fitted and it is written as a diffusers folder `run_dir/vae`
    (load it with `tokenizer: {kind: vae, vae_path: run_dir/vae}`); held-out reconstruction PSNR
    and LPIPS go to `run_dir/vae_eval.json`."""
    from mwmjax import vae as V
    from mwmjax.checkpoints import diffusers
    from mwmjax.train import vae as TV

    if distributed.process_count() > 1:
        raise MWMError("the VAE tokenizer trains in one process: run `mwm train vae` without --coordinator "
                       "(and without JAX_COORDINATOR_ADDRESS or a multi-task SLURM / MPI launch)")
    v = cfg.vae
    arch = v.arch
    if v.init:
        init_params, arch = diffusers.load_vae(v.init)
    ds, _ = dataset(cfg.data, "train")
    size = ds.frames(0, np.array([0])).shape[1]
    if size % arch.downsample_factor or (v.crop or size) % arch.downsample_factor:
        raise MWMError(f"frames ({size}) and vae.crop ({v.crop}) must be multiples of the VAE's downsampling "
                       f"factor {arch.downsample_factor}")
    lpips_params, lpips_cfg = cfg.lpips.load()
    recon = jax.jit(lambda p, x: jnp.clip(V.decode(p, arch, V.encode(p, arch, x)[0]), -1, 1))

    def grid(state, hb, step):
        x = np.asarray(hb["images"][:4])
        return [list(x), list(np.asarray(recon(state["params"], jnp.asarray(x))))]

    def fresh(key):
        return TV.init_state(init_params if v.init else V.init_vae(jax.random.fold_in(key, 11), arch))

    def finish(section, record, state, run_dir, step):
        params = jax.device_get(state["params"])
        shift, scale = TV.fit_latent_stats(params, arch, _frames(ds, section.fit_frames, record["seed"]))
        fitted = dataclasses.replace(arch, shift_factor=shift, scaling_factor=scale)
        folder = diffusers.save_vae(Path(run_dir) / "vae", params, fitted, sample_size=size)
        test, _ = dataset(cfg.data, "test")
        ev = TV.reconstruction_metrics(params, fitted, _frames(test, section.eval_frames, record["seed"] + 1),
                                       lpips_params, lpips_cfg)
        write_json(Path(run_dir) / "vae_eval.json", {"step": step, "split": "test", **ev})
        return {"model": str(folder), "eval": ev}

    return Stage("vae", ds, FrameSamples(v.crop), v.batch_size, v.steps, TV.vae_step, TV.VAESetup(arch, v, lpips_cfg),
                 lpips_params, fresh, grid, finish, caption="top: training frames; bottom: their reconstructions")
