"""The VAE trainer: its objective's terms, that it learns, and the latent scale it fits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import vae
from mwmjax.checkpoints import diffusers
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.train import vae as TV

CFG = vae.VAEConfig(block_out_channels=(8, 8), layers_per_block=1, norm_num_groups=4, scaling_factor=1.0)


def test_kl_divergence_by_hand():
    mean = jnp.array([[[[0.0, 1.0]]], [[[2.0, 0.0]]]])  # (2, 1, 1, 2)
    logvar = jnp.array([[[[0.0, np.log(2.0)]]], [[[0.0, 0.0]]]])
    # 0.5·Σ(μ² + σ² − 1 − log σ²): row 0: 0.5·(0 + (1 + 2 − 1 − log 2)) ; row 1: 0.5·4
    want = [0.5 * (2.0 - np.log(2.0)), 2.0]
    np.testing.assert_allclose(np.asarray(TV.kl_divergence(mean, logvar)), want, rtol=1e-6)


def _images(n, s=16, seed=0):
    # smooth random images: a few coloured gradients, the kind of thing an autoencoder can learn fast
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(-1, 1, s), np.linspace(-1, 1, s), indexing="ij")
    c = rng.uniform(-1, 1, (n, 3, 3))
    img = c[:, 0, None, None, :] * xx[None, :, :, None] + c[:, 1, None, None, :] * yy[None, :, :, None] + c[:, 2, None, None, :]
    return np.clip(img * 0.5, -1, 1).astype(np.float32)


@pytest.mark.long
def test_training_lowers_the_reconstruction_error():
    """On a fixed batch, 40 steps cut the L1 reconstruction error by more than 30 % (with LPIPS on,
    through a random LPIPS network: the test is of the optimisation, not of perceptual quality).
    Gradient ascent, or an update that ignores the gradient, fails this."""
    lcfg = LPIPSConfig("alex")
    lp = init_lpips(jax.random.PRNGKey(3), lcfg)
    tc = TV.VAETrainConfig(lr=2e-3, warmup=5, steps=40, lpips_weight=0.1)
    step = TV.make_train_step(CFG, tc, lcfg)
    state = TV.init_state(vae.init_vae(jax.random.PRNGKey(0), CFG))
    x = jnp.asarray(_images(8, 32))
    first = None
    for i in range(40):
        state, m = step(state, x, jax.random.PRNGKey(i), lp)
        first = float(m["l1"]) if first is None else first
    assert np.isfinite(float(m["loss"]))
    assert float(m["l1"]) < 0.7 * first, (first, float(m["l1"]))


def test_fit_latent_stats_gives_standardised_latents():
    params = vae.init_vae(jax.random.PRNGKey(1), CFG)
    x = _images(20, 16, seed=2)
    shift, scale = TV.fit_latent_stats(params, CFG, x, batch_size=7)  # batches that do not divide 20
    z = (np.asarray(vae.encode(params, CFG, jnp.asarray(x))[0]) - shift) * scale
    assert z.mean() == pytest.approx(0.0, abs=1e-5)
    assert z.std() == pytest.approx(1.0, rel=1e-4)


def test_config_refuses_a_loss_with_nothing_to_reconstruct():
    with pytest.raises(MWMError, match="reconstruction"):
        TV.VAETrainConfig(l1_weight=0.0, lpips_weight=0.0)
    with pytest.raises(MWMError, match=">= 0"):
        TV.VAETrainConfig(kl_weight=-1.0)


@pytest.mark.long
def test_run_vae_end_to_end_writes_a_diffusers_folder_load_vae_reads(tmp_path):
    """`mwm train vae` at toy size: built-in-world frames, 6 steps (4 on crops, then 2 more on whole
    frames from the first phase's folder), the fitted shift and scale in config.json, the folder
    read back by load_vae and the tokenizer path with the same reconstructions, the held-out
    reconstruction report, and an exact resume."""
    from pathlib import Path

    from mwmjax.tokenizer import TokenizerConfig, resolve_tokenizer
    from mwmjax.train import loop

    fx = Path(__file__).parent / "fixtures"
    base = {"stage": "vae", "seed": 0,
            "data": {"source": "sim", "dataset": "sim", "image_size": 32, "num_workers": 0,
                     "sim": {"seed": 3, "num_traj": 2, "traj_len": 12}},
            "lpips": {"net": "alex", "path": str(fx / "alexnet_features_random.pth"),
                      "lin_path": str(fx / "lpips_alex_lin_v0.1.pth")},
            "log": {"every": 1, "ckpt_every": 2, "sample_every": 4},
            "vae": {"arch": {"block_out_channels": [8, 8], "layers_per_block": 1, "norm_num_groups": 4},
                    "batch_size": 2, "steps": 4, "crop": 16, "lr": 1e-3, "warmup": 1, "lpips_weight": 0.0,
                    "fit_frames": 16, "eval_frames": 8}}
    out = loop.train("vae", base, tmp_path / "a", progress=False)
    folder = Path(out["model"])
    params, cfg = diffusers.load_vae(folder)
    assert cfg.block_out_channels == (8, 8) and cfg.shift_factor is not None and cfg.scaling_factor > 0
    assert (tmp_path / "a" / "samples" / "step_000004.png").exists()
    ev = out["eval"]
    assert ev["n"] == 8 and np.isfinite(ev["psnr"]) and 0 <= ev["lpips"]
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 32, 32, 3)), jnp.float32)
    ours = vae.decode(jax.device_get(out["state"]["params"]), cfg, vae.encode(out["state"]["params"], cfg, x)[0])
    np.testing.assert_allclose(np.asarray(vae.decode(params, cfg, vae.encode(params, cfg, x)[0])), np.asarray(ours),
                               rtol=0, atol=1e-6)
    _, tok = resolve_tokenizer(TokenizerConfig(kind="vae", vae_path=str(folder)))
    assert tok.vae.shift_factor == cfg.shift_factor and tok.vae.scaling_factor == cfg.scaling_factor

    # phase 2 continues from the folder on whole frames; 1 step, checkpoint, resume for the 2nd
    phase2 = {**base, "vae": {**base["vae"], "init": str(folder), "crop": None, "steps": 2}}
    full = loop.train("vae", phase2, tmp_path / "b", progress=False)
    loop.train("vae", phase2, tmp_path / "c", max_steps=1, progress=False)
    resumed = loop.train("vae", phase2, tmp_path / "c", resume=True, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(full["state"]["params"]), jax.tree_util.tree_leaves(resumed["state"]["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_vae_crop_must_fit_the_frames():
    from mwmjax.data import FrameSamples

    with pytest.raises(MWMError, match="crop"):
        FrameSamples(crop=0)
