"""Stage II ACC + ICSD: parity with MWM's objective, one compilation for every k, LoRA-only updates."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import cdit, lora, optim
from mwmjax import diffusion as D
from mwmjax.checkpoints.nwm import load_nwm
from mwmjax.lpips import LPIPSConfig, init_lpips, load_lpips
from mwmjax.tokenizer import pixel_tokenizer, vae_tokenizer
from mwmjax.train import acc


def nhwc(a):
    return np.moveaxis(a, -3, -1)


def test_loss_matches_mwm_reference(fixtures):
    """context_state="x0", the fixture's k and start noises, LPIPS on the reference's [0, 255] decode."""
    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)
    tok_params, tok_cfg = vae_tokenizer(fixtures / "vae_tiny")
    lp, lc = load_lpips("alex", fixtures / "alexnet_features_random.pth", fixtures / "lpips_alex_lin_v0.1.pth")
    d = np.load(fixtures / "acc_loss_mwm.npz")
    schedule = D.schedule_from_steps(list(d["timestep_map"]))
    c = acc.ACCConfig(context_state="x0", lpips_scale="[0,255]", lora=lora.LoRAConfig(r=4, dropout=0.0))
    adapters = lora.init(jax.random.PRNGKey(0), params, c.lora)  # B = 0: the adapted model is the base model
    ctx, targets, tl = acc.prepare_batch({"obs_latents": nhwc(d["x_cond"]), "target_latents": nhwc(d["target"])},
                                         tok_params, tok_cfg)
    start_noise = nhwc(d["noise"])[0::6]  # the frame's start draw; the 5 DDIM draws are multiplied by σ = 0
    loss, (per, mse, _) = jax.jit(acc.rollout_loss, static_argnums=(2,))(
        adapters, acc.Frozen(params, tok_params, lp), acc.ACCSetup(cfg, tok_cfg, c, lc),
        acc.RolloutBatch(ctx, targets, tl, d["actions"], d["rel_t"]), int(d["truncation_index"]), start_noise, None, schedule)
    np.testing.assert_allclose(np.asarray(per), d["loss"], atol=1e-4)
    np.testing.assert_allclose(np.asarray(mse), d["mse"], rtol=1e-4)


# a CDiT on the tiny VAE fixture's 4×4×4 latents (32×32 images)
VAE_CDIT = cdit.CDiTConfig(input_size=4, in_channels=4, hidden_size=32, depth=1, num_heads=2, context_size=2)


@pytest.fixture(scope="module")
def tiny():
    cfg = cdit.CDiTConfig(input_size=8, in_channels=3, hidden_size=48, depth=2, num_heads=4, context_size=2)
    params = cdit.init(jax.random.PRNGKey(0), cfg)
    # give the zero-initialised adaLN/final layers weights so gradients reach the adapters
    params = jax.tree_util.tree_map_with_path(
        lambda p, a: 0.02 * jax.random.normal(jax.random.PRNGKey(len(p)), a.shape) if "adaLN" in str(p) or "final" in str(p) else a,
        params)
    tok = pixel_tokenizer()
    lc = LPIPSConfig("alex")
    lp = init_lpips(jax.random.PRNGKey(3), lc)
    return cfg, params, tok, lc, lp


def _batch(key, b=2, n=3, ctx=2):
    ks = jax.random.split(key, 4)
    return {
        "obs": jax.random.uniform(ks[0], (b, ctx, 32, 32, 3), minval=-1, maxval=1)[:, :, ::4, ::4],
        "targets": jax.random.uniform(ks[1], (b, n, 32, 32, 3), minval=-1, maxval=1)[:, :, ::4, ::4],
        "actions": jax.random.normal(ks[2], (b, n, 3)) * 0.3,
        "rel_t": jnp.full((b, n), 1 / 128),
    }


def test_one_compile_every_k_and_frozen_backbone(tiny):
    cfg, params, tok, lc, lp = tiny
    c = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=4, alpha=4, dropout=0.1), lr=1e-2)
    state = acc.init_state(jax.random.PRNGKey(1), params, c)
    frozen = acc.Frozen(params, None, lp)
    before = jax.tree_util.tree_map(lambda a: np.asarray(a).tobytes(), params)
    traces = []

    def counted(state, batch, key, frozen):
        traces.append(1)
        return acc.acc_step(state, batch, key, frozen, acc.ACCSetup(cfg, tok, c, lc))

    step = jax.jit(counted)
    ks, losses = set(), []
    for i in range(20):
        state, m = step(state, _batch(jax.random.PRNGKey(100 + i)), jax.random.PRNGKey(i), frozen)
        ks.add(int(m["k"]))
        # the step's k is the named draw on its key's first split (whose law test_learning checks)
        assert int(m["k"]) == int(acc.truncation_index(jax.random.split(jax.random.PRNGKey(i), 3)[0], 9))
        losses.append(float(m["loss"]))
    assert len(traces) == 1, "acc_step retraced"
    assert len(ks) >= 3, ks
    assert all(np.isfinite(losses))
    after = jax.tree_util.tree_map(lambda a: np.asarray(a).tobytes(), params)
    assert before == after
    assert float(jnp.abs(state["lora"]["blocks.adaLN_modulation"]["B"]).max()) > 0  # adapters did move


def test_acc_step_applies_lora_dropout_only_when_configured(tiny):
    """The step hands its dropout key to the rollout when lora.dropout > 0: with adapters that are
    no longer zero, the same step key gives another loss with dropout 0.5 than with none."""
    cfg, params, tok, lc, lp = tiny
    adapters = acc.init_state(jax.random.PRNGKey(1), params, acc.ACCConfig(lora=lora.LoRAConfig(r=4)))["lora"]
    adapters = jax.tree_util.tree_map(lambda a: a + 0.1, adapters)  # B ≠ 0: dropout changes the output
    state = {"lora": adapters, "opt": optim.adamw_init(adapters)}
    b, frozen = _batch(jax.random.PRNGKey(7), n=1), acc.Frozen(params, None, lp)

    def loss(dropout):
        c = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=4, dropout=dropout))
        return float(acc.make_acc_step(acc.ACCSetup(cfg, tok, c, lc), donate=False)(state, b, jax.random.PRNGKey(3),
                                                                                   frozen)[1]["loss"])

    assert loss(0.5) != loss(0.0)


def test_acc_step_encodes_images_with_the_frozen_tokenizer(fixtures):
    """With a VAE tokenizer the step encodes image batches through `frozen.tok_params` (the
    posterior mean): the same loss as the batch given as pre-encoded latents."""
    from mwmjax.tokenizer import tokenizer_encode

    tok_params, tok_cfg = vae_tokenizer(fixtures / "vae_tiny")
    cfg = VAE_CDIT
    params = jax.jit(cdit.init, static_argnums=1)(jax.random.PRNGKey(0), cfg)  # compiled: faster than op by op
    params = jax.tree_util.tree_map_with_path(
        lambda p, a: 0.02 * jax.random.normal(jax.random.PRNGKey(len(p)), a.shape) if "final" in str(p) else a, params)
    c = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=4, dropout=0.0))
    step = acc.make_acc_step(acc.ACCSetup(cfg, tok_cfg, c, LPIPSConfig("alex")), donate=False)
    state = acc.init_state(jax.random.PRNGKey(1), params, c)
    frozen = acc.Frozen(params, tok_params, None)
    ks = jax.random.split(jax.random.PRNGKey(2), 3)
    images = {"obs": jax.random.uniform(ks[0], (1, 2, 32, 32, 3), minval=-1, maxval=1),
              "targets": jax.random.uniform(ks[1], (1, 1, 32, 32, 3), minval=-1, maxval=1),
              "actions": jax.random.normal(ks[2], (1, 1, 3)) * 0.3, "rel_t": jnp.full((1, 1), 1 / 128)}
    enc = jax.jit(lambda a: tokenizer_encode(tok_params, tok_cfg, a.reshape((-1,) + a.shape[2:])).reshape(a.shape[:2] + (4, 4, 4)))
    latents = {"obs_latents": enc(images["obs"]), "target_latents": enc(images["targets"]), "targets": images["targets"],
               "actions": images["actions"], "rel_t": images["rel_t"]}
    key = jax.random.PRNGKey(4)
    a, b = step(state, images, key, frozen)[1], step(state, latents, key, frozen)[1]
    assert float(a["loss"]) > 0
    np.testing.assert_allclose(float(a["loss"]), float(b["loss"]), rtol=1e-5)


def test_prepare_batch_keeps_the_given_images_and_decodes_only_missing_ones(fixtures):
    """Target images the batch carries are the LPIPS targets as they are (a VAE round trip would
    change them); a batch of latents alone gets its targets decoded from them."""
    from mwmjax.tokenizer import tokenizer_decode, tokenizer_encode

    tok_params, tok_cfg = vae_tokenizer(fixtures / "vae_tiny")
    ks = jax.random.split(jax.random.PRNGKey(0), 2)
    obs, targets = (jax.random.uniform(k, (1, n, 32, 32, 3), minval=-1, maxval=1) for k, n in zip(ks, (2, 3)))
    ctx, got, tl = acc.prepare_batch({"obs": obs, "targets": targets}, tok_params, tok_cfg)
    np.testing.assert_array_equal(got, targets)
    np.testing.assert_allclose(tl[0], tokenizer_encode(tok_params, tok_cfg, targets[0]), rtol=1e-5, atol=1e-6)
    assert ctx.shape == (1, 2, 4, 4, 4)
    _, decoded, tl2 = acc.prepare_batch({"obs_latents": ctx, "target_latents": tl}, tok_params, tok_cfg)
    np.testing.assert_array_equal(tl2, tl)
    np.testing.assert_allclose(decoded[0], tokenizer_decode(tok_params, tok_cfg, tl[0]), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(decoded - targets).max()) > 0.1  # so keeping the given images is observable


def test_latent_losses_are_the_per_sample_mean_error():
    """loss "l2" is the latent mse and "l1" the mean absolute latent error, per sample (no images
    needed); both report the latent mse beside."""
    rng = np.random.default_rng(0)
    x0, target = (jnp.asarray(rng.normal(size=(2, 4, 4, 3)), jnp.float32) for _ in range(2))
    mse = np.mean((np.asarray(x0) - np.asarray(target)) ** 2, axis=(1, 2, 3))
    mae = np.mean(np.abs(np.asarray(x0) - np.asarray(target)), axis=(1, 2, 3))
    for loss, want in (("l2", mse), ("l1", mae)):
        got, got_mse = acc.frame_loss(x0, target, None, None, acc.ACCConfig(loss=loss), None, None)
        np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=loss)
        np.testing.assert_allclose(got_mse, mse, rtol=1e-6, err_msg=loss)


def test_pixel_losses_are_the_per_sample_mean_error_of_the_decoded_frames():
    """loss "pixel_l2" / "pixel_l1" is the mean squared / absolute error of the decoded
    prediction to the target image, per sample, the prediction clipped to [−1, 1] with `clip`;
    the latent mse is reported beside."""
    rng = np.random.default_rng(1)
    x0, target = (jnp.asarray(rng.normal(size=(2, 4, 4, 3)), jnp.float32) for _ in range(2))
    pred, img = (jnp.asarray(rng.uniform(-1.5, 1.5, size=(2, 8, 8, 3)), jnp.float32) for _ in range(2))
    mse = np.mean((np.asarray(x0) - np.asarray(target)) ** 2, axis=(1, 2, 3))
    for clip in (False, True):
        p = np.clip(np.asarray(pred), -1, 1) if clip else np.asarray(pred)
        e = p - np.asarray(img)
        for loss, want in (("pixel_l2", np.mean(e**2, axis=(1, 2, 3))), ("pixel_l1", np.mean(np.abs(e), axis=(1, 2, 3)))):
            got, got_mse = acc.frame_loss(x0, target, pred, img, acc.ACCConfig(loss=loss), None, None, clip)
            np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=f"{loss} clip={clip}")
            np.testing.assert_allclose(got_mse, mse, rtol=1e-6)
    assert not np.allclose(np.clip(np.asarray(pred), -1, 1), np.asarray(pred))  # so the clip is observable


@pytest.mark.parametrize("k", [0, 3])
def test_x0_and_renoised_contexts_against_a_hand_written_rollout(tiny, k):
    """context_state "x0" pushes x̂0 of the truncated chain at t_k (MWM's released code) and
    "renoised" pushes q_sample(x̂0, t_{k−1}) with the given fresh noise (MWM code's
    p_sample_skip; x̂0 itself at k = 0): each frame's state against a loop written out here."""
    cfg, params, tok, lc, lp = tiny
    b = _batch(jax.random.PRNGKey(7))
    ctx, targets, tl = acc.prepare_batch(b, None, tok)
    noise = jax.random.normal(jax.random.PRNGKey(8), (3, 2, 8, 8, 3))
    fresh = jax.random.normal(jax.random.PRNGKey(10), (3, 2, 8, 8, 3))
    data = acc.RolloutBatch(ctx, targets, tl, b["actions"], b["rel_t"])
    for mode in ("x0", "renoised"):
        c = acc.ACCConfig(loss="l2", subset="inference", context_state=mode, lora=lora.LoRAConfig(r=4, dropout=0.0))
        adapters = acc.init_state(jax.random.PRNGKey(1), params, c)["lora"]
        s = c.schedule()
        _, (_, _, states) = acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c, lc), data,
                                             jnp.asarray(k), noise, None, renoise=fresh)
        context = ctx
        for tau in range(3):
            fn = lambda x, t: cdit.apply(params, cfg, x, t, b["actions"][:, tau], context, b["rel_t"][:, tau])
            x = noise[tau]
            for i in range(s.num_steps - 1, k, -1):  # deterministic DDIM from the top down to t_{k+1}
                x, _ = D.ddim_step(s, fn(x, jnp.full((2,), s.timestep_map[i])), x, i)
            eps = fn(x, jnp.full((2,), s.timestep_map[k]))[..., :3]
            x0 = D.predict_xstart(s, x, k, eps)
            want = x0 if (mode == "x0" or k == 0) else D.q_sample(s, x0, k - 1, fresh[tau])
            np.testing.assert_allclose(states[:, tau], want, rtol=1e-4, atol=1e-5, err_msg=f"{mode} frame {tau}")
            context = jnp.concatenate([context[:, 1:], want[:, None]], axis=1)
    c = acc.ACCConfig(loss="l2", subset="inference", context_state="renoised", lora=lora.LoRAConfig(r=4, dropout=0.0))
    with pytest.raises(ValueError, match="renoise"):
        acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c, lc), data, jnp.asarray(k), noise,
                         None)


def test_lpips_clip_reaches_the_loss(tiny, monkeypatch):
    """lpips_clip: "always" clips the decoded prediction to [−1, 1] before LPIPS, "never" does
    not, "vae" clips only with a VAE tokenizer (so not with this pixel tokenizer); frame_loss with
    clip=True is LPIPS of the clipped frame."""
    cfg, params, tok, lc, lp = tiny
    adapters = acc.init_state(jax.random.PRNGKey(1), params, acc.ACCConfig(lora=lora.LoRAConfig(r=4)))["lora"]
    b = _batch(jax.random.PRNGKey(5), n=1)
    ctx, targets, tl = acc.prepare_batch(b, None, tok)
    data = acc.RolloutBatch(ctx, targets, tl, b["actions"], b["rel_t"])
    seen, frame_loss = [], acc.frame_loss
    monkeypatch.setattr(acc, "frame_loss", lambda *a: seen.append(a[-1]) or frame_loss(*a))
    for clip in ("always", "never", "vae"):
        c = acc.ACCConfig(loss="l2", lpips_clip=clip, lora=lora.LoRAConfig(r=4, dropout=0.0))
        acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c, lc), data, jnp.asarray(4),
                         jnp.zeros((1, 2, 8, 8, 3)), None)
    assert seen == [True, False, False]
    # (LPIPS needs frames of 32 pixels or more: the AlexNet's first convolution has stride 4)
    x = 1.5 * jax.random.normal(jax.random.PRNGKey(0), (2, 32, 32, 3))
    y = jax.random.uniform(jax.random.PRNGKey(1), (2, 32, 32, 3), minval=-1, maxval=1)
    z = jnp.zeros((2, 4, 4, 3))
    c = acc.ACCConfig(loss="lpips")
    clipped = frame_loss(z, z, x, y, c, lp, lc, clip=True)[0]
    assert np.isfinite(clipped).all()
    np.testing.assert_allclose(clipped, frame_loss(z, z, jnp.clip(x, -1, 1), y, c, lp, lc)[0], rtol=1e-6)
    assert not np.allclose(clipped, frame_loss(z, z, x, y, c, lp, lc)[0])


def test_lpips_clip_vae_clips_with_a_vae_tokenizer(fixtures, monkeypatch):
    """With a VAE tokenizer (the reference's case) lpips_clip "vae" clips like "always"; "never"
    does not."""
    tok_params, tok_cfg = vae_tokenizer(fixtures / "vae_tiny")
    cfg = VAE_CDIT
    params = cdit.init(jax.random.PRNGKey(0), cfg)
    adapters = acc.init_state(jax.random.PRNGKey(1), params, acc.ACCConfig(lora=lora.LoRAConfig(r=4)))["lora"]
    ks = jax.random.split(jax.random.PRNGKey(2), 3)
    data = acc.RolloutBatch(jax.random.normal(ks[0], (1, 2, 4, 4, 4)), jnp.zeros((1, 1, 32, 32, 3)),
                            jax.random.normal(ks[1], (1, 1, 4, 4, 4)), jax.random.normal(ks[2], (1, 1, 3)),
                            jnp.full((1, 1), 1 / 128))
    seen, frame_loss = [], acc.frame_loss
    monkeypatch.setattr(acc, "frame_loss", lambda *a: seen.append(a[-1]) or frame_loss(*a))
    for clip in ("vae", "never", "always"):
        c = acc.ACCConfig(loss="l2", lpips_clip=clip, lora=lora.LoRAConfig(r=4, dropout=0.0))
        acc.rollout_loss(adapters, acc.Frozen(params, tok_params, None), acc.ACCSetup(cfg, tok_cfg, c, LPIPSConfig("alex")),
                         data, jnp.asarray(4), jnp.zeros((1, 1, 4, 4, 4)), None)
    assert tok_cfg.kind == "vae" and seen == [True, False, True]


def test_gradient_only_for_lora_leaves(tiny):
    """The differentiated argument is the adapter tree alone: the backbone never gets a gradient."""
    cfg, params, tok, lc, lp = tiny
    c = acc.ACCConfig(loss="lpips", lora=lora.LoRAConfig(r=4, alpha=4, dropout=0.0))
    adapters = acc.init_state(jax.random.PRNGKey(1), params, c)["lora"]
    b = _batch(jax.random.PRNGKey(5))
    ctx, targets, tl = acc.prepare_batch(b, None, tok)
    noise = jax.random.normal(jax.random.PRNGKey(6), (3, 2, 8, 8, 3))
    f = lambda ad: acc.rollout_loss(ad, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c, lc),
                                    acc.RolloutBatch(ctx, targets, tl, b["actions"], b["rel_t"]), jnp.asarray(2), noise,
                                    None)[0]
    g = jax.grad(f)(adapters)
    assert sorted(g) == sorted(adapters)
    gb = np.asarray(g["blocks.adaLN_modulation"]["B"])
    assert np.isfinite(gb).all() and np.abs(gb).max() > 0
    # the jaxpr of the gradient holds no cotangent for a backbone leaf: it is a closed-over constant
    jaxpr = jax.make_jaxpr(jax.grad(f))(adapters)
    assert len(jaxpr.out_avals) == len(jax.tree_util.tree_leaves(adapters))


def test_truncation_extremes_agree_with_plain_ddim(tiny):
    """k = 0 with ICSD pushes the full 5-step DDIM sample: the context equals ordinary inference."""
    cfg, params, tok, lc, lp = tiny
    c = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=4, dropout=0.0))
    s = c.schedule()
    x_T = jax.random.normal(jax.random.PRNGKey(0), (2, 8, 8, 3))
    xc = jax.random.normal(jax.random.PRNGKey(1), (2, 2, 8, 8, 3))
    y, r = jnp.zeros((2, 3)), jnp.full((2,), 1 / 128)
    fn = lambda x, t: cdit.apply(params, cfg, x, t, y, xc, r)
    full = D.ddim_sample(fn, s, x_T)
    x_k = D.sample(fn, s, x_T, start=s.num_steps - 1, stop=1)
    eps = fn(x_k, jnp.full((2,), s.timestep_map[0]))[..., :3]
    x0 = D.predict_xstart(s, x_k, 0, eps)
    np.testing.assert_allclose(D.ddim_step_from_x0(s, x0, x_k, 0), full, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(D.sample(fn, s, x_T, start=s.num_steps - 1, stop=0), full, rtol=1e-6)


@pytest.mark.parametrize("subset,k", [("inference", 0), ("inference", 2), ("inference", 4), ("reference", 0),
                                      ("reference", 8)])
def test_icsd_context_is_the_five_step_inference_state(tiny, subset, k):
    """With ICSD every pushed state is exactly what plain 5-step DDIM would produce from the same
    start noise and context, whatever the subset and k, and with LoRA dropout on (inference has
    none); with "x0" it is x̂0 at t_k, which is the inference state only at the inference
    subset's last step."""
    cfg, params, tok, lc, lp = tiny
    c = acc.ACCConfig(loss="l2", subset=subset, lora=lora.LoRAConfig(r=4, dropout=0.5))
    adapters = acc.init_state(jax.random.PRNGKey(1), params, c)["lora"]
    b = _batch(jax.random.PRNGKey(7))
    ctx, targets, tl = acc.prepare_batch(b, None, tok)
    noise = jax.random.normal(jax.random.PRNGKey(8), (3, 2, 8, 8, 3))
    s = c.inference_schedule()
    assert s.num_steps == 5 and c.schedule().num_steps == (9 if subset == "reference" else 5)
    data = acc.RolloutBatch(ctx, targets, tl, b["actions"], b["rel_t"])
    _, (_, _, states) = acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c, lc), data,
                                         jnp.asarray(k), noise, jax.random.PRNGKey(9))
    context = ctx
    for tau in range(3):
        fn = lambda x, t: cdit.apply(params, cfg, x, t, b["actions"][:, tau], context, b["rel_t"][:, tau])
        want = D.ddim_sample(fn, s, noise[tau])
        np.testing.assert_allclose(states[:, tau], want, rtol=1e-4, atol=1e-5)
        context = jnp.concatenate([context[:, 1:], want[:, None]], axis=1)
    c0 = acc.ACCConfig(loss="l2", subset=subset, context_state="x0", lora=lora.LoRAConfig(r=4, dropout=0.0))
    _, (_, _, states_x0) = acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, c0, lc), data,
                                            jnp.asarray(k), noise, None)
    same = np.allclose(states_x0, states, atol=1e-5)
    assert same == (subset == "inference" and k == 0)  # there the inference chain ends at x̂0 itself


def test_reference_subset_and_dropout_per_call(tiny, monkeypatch):
    """The default subset is MWM's {100, …, 900}; LoRA dropout draws a fresh mask for every model
    call of the training chain and the live call (torch draws one per forward), and none in the
    ICSD inference chain."""
    cfg, params, tok, lc, lp = tiny
    c = acc.ACCConfig()
    assert c.subset == "reference" and list(c.schedule().timestep_map) == list(range(100, 1000, 100))
    assert list(acc.ACCConfig(subset="inference").schedule().timestep_map) == [0, 250, 500, 749, 999]
    with pytest.raises(ValueError, match="subset"):
        acc.ACCConfig(subset="ddim")
    adapters = acc.init_state(jax.random.PRNGKey(1), params, acc.ACCConfig(lora=lora.LoRAConfig(r=4, dropout=0.5)))["lora"]
    adapters = jax.tree_util.tree_map(lambda a: a + 0.1, adapters)  # B ≠ 0: dropout changes the output
    b = _batch(jax.random.PRNGKey(7), n=1)
    ctx, targets, tl = acc.prepare_batch(b, None, tok)
    noise = jax.random.normal(jax.random.PRNGKey(8), (1, 2, 8, 8, 3))
    data = acc.RolloutBatch(ctx, targets, tl, b["actions"], b["rel_t"])

    @functools.partial(jax.jit, static_argnums=0)  # compiled: faster than op by op; eager below
    def rollout(dropout, key, k):
        cc = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=4, dropout=dropout))
        return acc.rollout_loss(adapters, acc.Frozen(params, None, lp), acc.ACCSetup(cfg, tok, cc, lc), data, k, noise,
                                key)[0]

    loss = lambda dropout, key, k: float(rollout(dropout, key, jnp.asarray(k)))  # noqa: E731

    # without dropout the key is irrelevant; with it two keys give two losses
    assert loss(0.0, None, 3) == loss(0.0, jax.random.PRNGKey(0), 3)
    assert loss(0.5, jax.random.PRNGKey(0), 3) != loss(0.5, jax.random.PRNGKey(1), 3)
    # the keys every inject() call gets, run eagerly: k = 3 of 9 -> 5 chain calls (900 … 500), the
    # live call at 400, then 5 ICSD calls without a key
    seen = []
    inject = lora.inject

    def spy(params, lora_params, cfg, dropout_key=None, scale=None):
        seen.append(None if dropout_key is None else np.asarray(jax.random.key_data(dropout_key)
                                                                if jnp.issubdtype(dropout_key.dtype, jax.dtypes.prng_key)
                                                                else dropout_key).tobytes())
        return inject(params, lora_params, cfg, dropout_key, scale)

    monkeypatch.setattr(acc.lora, "inject", spy)
    with jax.disable_jit():
        loss(0.5, jax.random.PRNGKey(0), 3)
    keyed, unkeyed = [s for s in seen if s is not None], [s for s in seen if s is None]
    assert len(keyed) == 6 and len(set(keyed)) == 6, len(keyed)
    assert len(unkeyed) == 5
