"""Training moves the right way: Stage I and ACC steps lower their losses on a fixed batch, the EMA
follows the parameters at its configured rate, and the ACC truncation index is uniform over the
training subset. (Parity tests prove each formula; these catch a step that climbs instead.)"""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from mwmjax import cdit, lora
from mwmjax.data import AccSamples
from mwmjax.lpips import load_lpips
from mwmjax.model import load_model
from mwmjax.tokenizer import pixel_tokenizer
from mwmjax.train import acc, stage1
from mwmjax.train import config as C

ROOT = Path(__file__).resolve().parents[1]
DEMO_STAGE1 = ROOT / "mwmjax" / "assets" / "demo" / "stage1.safetensors"


# ============================================================================ Stage I
MC = cdit.CDiTConfig(input_size=4, patch_size=2, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=2)
S1 = stage1.Stage1Config(lr=3e-3, ema_decay=0.9)


@pytest.fixture(scope="module")
def stage1_run():
    """A fresh CDiT trained 30 Stage I steps on one fixed batch of 4 observations × 2 goals;
    the loss is measured by the same compiled step (its metrics are the loss before the update)
    on 8 held-out keys, i.e. 64 (t, noise) draws, before and after."""
    rng = np.random.default_rng(0)
    batch = {"obs_latents": jnp.asarray(rng.normal(0, 0.5, (4, 2, 4, 4, 3)), jnp.float32),
             "goal_latents": jnp.asarray(rng.normal(0, 0.5, (4, 2, 4, 4, 3)), jnp.float32),
             "actions": jnp.asarray(rng.normal(0, 0.3, (4, 2, 3)), jnp.float32),
             "rel_t": jnp.full((4, 2), 1 / 128, jnp.float32)}
    step = stage1.make_train_step(stage1.Stage1Setup(MC, pixel_tokenizer(), S1), donate=False)
    state = stage1.init_state(cdit.init(jax.random.PRNGKey(0), MC))

    def measured(st):
        return float(np.mean([step(st, batch, jax.random.PRNGKey(10_000 + j), None)[1]["loss"] for j in range(8)]))

    before = measured(state)
    first = None
    for i in range(30):
        new, _ = step(state, batch, jax.random.PRNGKey(i), None)
        first = first or (state, new)
        state = new
    return {"before": before, "after": measured(state), "first": first, "step": step, "batch": batch}


def test_stage1_steps_lower_the_loss(stage1_run):
    # Measured: 1.06 -> 0.32 (x0.30); with the update's sign flipped it rises to ~1.5e4.
    before, after = stage1_run["before"], stage1_run["after"]
    assert np.isfinite(after) and after < 0.5 * before, (before, after)


def test_ema_moves_toward_the_params_at_the_configured_rate(stage1_run):
    """ema' = d·ema + (1 − d)·params' with params' the updated parameters, d = ema_decay; from an
    EMA that differs from the parameters, so a wrong rate, a wrong sign or the stale params show."""
    step, batch = stage1_run["step"], stage1_run["batch"]
    state, _ = stage1_run["first"]
    state = {**state, "ema": jax.tree_util.tree_map(lambda p: p + 1.0, state["params"])}
    new, _ = step(state, batch, jax.random.PRNGKey(3), None)
    d = S1.ema_decay
    leaves = jax.tree_util.tree_leaves
    assert len(leaves(new["ema"])) == len(leaves(new["params"])) > 0
    for e0, p1, e1 in zip(leaves(state["ema"]), leaves(new["params"]), leaves(new["ema"])):
        e0, p1, e1 = (np.asarray(a, np.float64) for a in (e0, p1, e1))
        np.testing.assert_allclose(e1, d * e0 + (1 - d) * p1, rtol=0, atol=1e-6)
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree_util.tree_leaves(new["params"]),
                                                                        jax.tree_util.tree_leaves(state["params"]))]
    assert max(moved) > 1e-4  # the parameters did change, so params' ≠ params is tested


def _same(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                                             jax.tree_util.tree_leaves(b)))


def test_stage1_step_reports_its_metrics_and_reads_every_setting_from_hypers(stage1_run):
    """The compiled step's metrics are loss, mse, vb, grad_norm and the lr it used; hypers passed
    to it replace the config's values (one compiled step serves a sweep): lr 0 leaves the
    parameters, a weight decay or a clip norm changes the update, EMA decay 0 makes the EMA the
    new parameters."""
    step, batch = stage1_run["step"], stage1_run["batch"]
    state, _ = stage1_run["first"]
    key = jax.random.PRNGKey(5)
    new, m = step(state, batch, key, None)
    assert set(m) == {"loss", "mse", "vb", "grad_norm", "lr"} and float(m["lr"]) == pytest.approx(S1.lr)
    assert float(m["grad_norm"]) > 0 and float(m["mse"]) > 0
    h = S1.hypers()
    assert _same(step(state, batch, key, None, h)[0], new)  # the config's own values: the same update
    still, m0 = step(state, batch, key, None, dataclasses.replace(h, lr=np.float32(0.0)))
    assert float(m0["lr"]) == 0.0 and _same(still["params"], state["params"])
    for change in ({"weight_decay": np.float32(0.5)}, {"clip_norm": np.float32(1e-9)}):
        other, _ = step(state, batch, key, None, dataclasses.replace(h, **change))
        assert not _same(other["params"], new["params"]), change
    ema0, _ = step(state, batch, key, None, dataclasses.replace(h, ema_decay=np.float32(0.0)))
    assert _same(ema0["ema"], ema0["params"])


def test_stage1_step_follows_its_lr_schedule_from_the_optimiser_step():
    cfg = stage1.Stage1Config(lr=3e-3, lr_schedule="warmup_constant", warmup=4)
    step = stage1.make_train_step(stage1.Stage1Setup(MC, pixel_tokenizer(), cfg), donate=False)
    rng = np.random.default_rng(1)
    batch = {"obs_latents": jnp.asarray(rng.normal(0, 0.5, (2, 2, 4, 4, 3)), jnp.float32),
             "goal_latents": jnp.asarray(rng.normal(0, 0.5, (2, 1, 4, 4, 3)), jnp.float32),
             "actions": jnp.zeros((2, 1, 3), jnp.float32), "rel_t": jnp.full((2, 1), 1 / 128, jnp.float32)}
    state = stage1.init_state(cdit.init(jax.random.PRNGKey(0), MC))
    lrs = []
    for i in range(3):
        state, m = step(state, batch, jax.random.PRNGKey(i), None)
        lrs.append(float(m["lr"]))
    np.testing.assert_allclose(lrs, [0.0, 3e-3 / 4, 3e-3 / 2], rtol=1e-6)


def test_compiled_steps_donate_the_training_state_not_the_batch():
    """Both compiled steps (default donate=True) hand the old state's buffers to the new state, so
    a run holds one copy of parameters and optimiser moments; the batch and the frozen weights stay
    the caller's. (JAX's CPU backend donates too: a donated array reads as deleted.)"""
    rng = np.random.default_rng(1)
    arr = lambda *shape: jnp.asarray(rng.normal(0, 0.5, shape), jnp.float32)  # noqa: E731
    params = cdit.init(jax.random.PRNGKey(0), MC)
    s1_batch = {"obs_latents": arr(2, 2, 4, 4, 3), "goal_latents": arr(2, 1, 4, 4, 3),
                "actions": jnp.zeros((2, 1, 3), jnp.float32), "rel_t": jnp.full((2, 1), 1 / 128, jnp.float32)}
    state = stage1.init_state(jax.tree_util.tree_map(jnp.copy, params))  # its own buffers: they are donated
    stage1.make_train_step(stage1.Stage1Setup(MC, pixel_tokenizer(), S1))(state, s1_batch, jax.random.PRNGKey(0), None)
    c = acc.ACCConfig(loss="l2", lora=lora.LoRAConfig(r=2, dropout=0.0))
    acc_state = acc.init_state(jax.random.PRNGKey(1), params, c)
    acc_batch = {"obs": arr(1, 2, 4, 4, 3), "targets": arr(1, 1, 4, 4, 3), "actions": arr(1, 1, 3),
                 "rel_t": jnp.full((1, 1), 1 / 128, jnp.float32)}
    frozen = acc.Frozen(params, None, None)
    acc.make_acc_step(acc.ACCSetup(MC, pixel_tokenizer(), c))(acc_state, acc_batch, jax.random.PRNGKey(0), frozen)
    deleted = lambda tree: [a.is_deleted() for a in jax.tree_util.tree_leaves(tree)]  # noqa: E731
    assert all(deleted(state["params"])) and all(deleted(acc_state["lora"]))
    assert not any(deleted(s1_batch) + deleted(acc_batch) + deleted(frozen.params))


def test_stage1_hypers_carry_each_setting_in_its_own_field():
    h = stage1.Stage1Config(lr=1e-3, weight_decay=0.02, clip_norm=None, ema_decay=0.99).hypers()
    assert (h.lr, h.weight_decay, h.clip_norm, h.ema_decay) == (np.float32(1e-3), np.float32(0.02), np.inf, np.float32(0.99))
    assert all(isinstance(v, np.float32) for v in (h.lr, h.weight_decay, h.clip_norm, h.ema_decay))
    assert stage1.Stage1Config(clip_norm=3.0).hypers().clip_norm == np.float32(3.0)


def test_learning_rate_scales_the_base_it_is_given():
    const = stage1.Stage1Config(lr=1e-3, lr_schedule="constant")
    assert float(stage1.learning_rate(const, 5)) == pytest.approx(1e-3)
    assert float(stage1.learning_rate(const, 5, np.float32(2e-3))) == pytest.approx(2e-3)
    warm = stage1.Stage1Config(lr=1e-3, lr_schedule="warmup_constant", warmup=10)
    assert float(stage1.learning_rate(warm, 5, np.float32(2e-3))) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="lr_schedule"):
        stage1.Stage1Config(lr_schedule="linear")


def test_encode_batch_encodes_images_and_passes_latents_through():
    from mwmjax.tokenizer import tokenizer_encode

    tok = pixel_tokenizer(space_to_depth=2)
    rng = np.random.default_rng(2)
    obs = jnp.asarray(rng.uniform(-1, 1, (2, 2, 8, 8, 3)), jnp.float32)
    goals = jnp.asarray(rng.uniform(-1, 1, (2, 3, 8, 8, 3)), jnp.float32)
    ctx, gl = stage1.encode_batch({"obs": obs, "goals": goals}, None, tok)
    want = lambda x: tokenizer_encode(None, tok, x.reshape((-1, 8, 8, 3))).reshape(x.shape[:2] + (4, 4, 12))  # noqa: E731
    np.testing.assert_array_equal(np.asarray(ctx), np.asarray(want(obs)))
    np.testing.assert_array_equal(np.asarray(gl), np.asarray(want(goals)))
    c2, g2 = stage1.encode_batch({"obs": obs, "goals": goals, "obs_latents": ctx + 1, "goal_latents": gl - 1}, None, tok)
    np.testing.assert_array_equal(np.asarray(c2), np.asarray(ctx + 1))
    np.testing.assert_array_equal(np.asarray(g2), np.asarray(gl - 1))


def test_encode_batch_draws_from_the_vae_posterior_with_its_key(fixtures):
    """With a VAE tokenizer encode_batch uses the given weights, and a key draws from the
    posterior (as the reference's `latent_dist.sample()`); without one it is the mean."""
    from mwmjax.tokenizer import tokenizer_encode, vae_tokenizer

    params, tok = vae_tokenizer(fixtures / "vae_tiny")
    obs = jax.random.uniform(jax.random.PRNGKey(0), (1, 2, 32, 32, 3), minval=-1, maxval=1)
    batch, key = {"obs": obs, "goals": obs[:, :1]}, jax.random.PRNGKey(1)
    mean = tokenizer_encode(params, tok, obs[0])
    drawn, _ = stage1.encode_batch(batch, params, tok, key)
    np.testing.assert_allclose(drawn[0], tokenizer_encode(params, tok, obs[0], key), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stage1.encode_batch(batch, params, tok)[0][0], mean, rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(drawn[0] - mean).max()) > 1e-3


def test_stage1_step_encodes_images_with_its_weights_and_encode_key(monkeypatch):
    """The Stage I step hands encode_batch the tokenizer weights and config it is given and the
    first half of its key (a posterior draw, as the reference's `latent_dist.sample()`; that
    encode_batch draws with it is tested above). Run eagerly with a free loss, so the values can
    be compared."""
    seen, encode_batch = [], stage1.encode_batch
    monkeypatch.setattr(stage1, "encode_batch", lambda b, p, t, k=None: seen.append((p, t, k)) or encode_batch(b, p, t, k))
    monkeypatch.setattr(stage1, "loss_fn", lambda params, *a: (jnp.sum(params["w"]), {}))  # one leaf: eager is cheap
    mc = cdit.CDiTConfig(input_size=4, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=1)
    tok, weights = pixel_tokenizer(pool=2), {"unused": jnp.zeros(())}
    batch = {"obs": jnp.zeros((1, 1, 8, 8, 3)), "goals": jnp.zeros((1, 1, 8, 8, 3)), "actions": jnp.zeros((1, 1, 3)),
             "rel_t": jnp.zeros((1, 1))}
    key = jax.random.PRNGKey(4)
    stage1.train_step(stage1.init_state({"w": jnp.ones((2,))}), batch, key, weights, stage1.Stage1Setup(mc, tok, S1))
    (p, t, k), = seen
    assert p is weights and t == tok
    np.testing.assert_array_equal(k, jax.random.split(key)[0])
    stage1.make_train_step(stage1.Stage1Setup(mc, tok, S1), donate=False)(stage1.init_state({"w": jnp.ones((2,))}), batch,
                                                                          key, weights)
    assert jax.tree_util.tree_structure(seen[1][0]) == jax.tree_util.tree_structure(weights)  # traced, the same tree


def test_stage1_step_trains_the_process_of_its_num_diffusion_steps(monkeypatch):
    """train.num_diffusion_steps sets the process the loss draws from (every step of it kept). Run
    eagerly with a free loss that records its schedule."""
    seen = []
    monkeypatch.setattr(stage1, "loss_fn", lambda params, m, schedule, *a: seen.append(schedule) or (jnp.sum(params["w"]), {}))
    mc = cdit.CDiTConfig(input_size=4, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=1)
    batch = {"obs": jnp.zeros((1, 1, 4, 4, 3)), "goals": jnp.zeros((1, 1, 4, 4, 3)), "actions": jnp.zeros((1, 1, 3)),
             "rel_t": jnp.zeros((1, 1))}
    setup = stage1.Stage1Setup(mc, pixel_tokenizer(), dataclasses.replace(S1, num_diffusion_steps=100))
    stage1.train_step(stage1.init_state({"w": jnp.ones((2,))}), batch, jax.random.PRNGKey(0), None, setup)
    (s,) = seen
    assert s.num_steps == 100
    np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1 - stage1.D.linear_betas(100)), rtol=1e-6)


def test_stage1_context_noise_reaches_the_model_as_the_level_drawn(monkeypatch):
    """With train.context_noise_max > 0 the step noises the context with `noise_context` (from
    the loss key's second half) and hands the loss that noised context and its level, which the
    loss passes to the model at every call. Run eagerly with the model recorded."""
    seen = []

    def model(params, cfg, x, t, y, x_cond, rel_t, ctx_noise=None):
        seen.append((x_cond, ctx_noise))
        return jnp.zeros(x.shape[:-1] + (2 * x.shape[-1],), x.dtype)

    monkeypatch.setattr(stage1.cdit, "apply", model)
    mc = cdit.CDiTConfig(input_size=4, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=1,
                         context_noise=True)
    rng = np.random.default_rng(0)
    batch = {"obs": jnp.asarray(rng.uniform(-1, 1, (2, 1, 4, 4, 3)), jnp.float32),
             "goals": jnp.asarray(rng.uniform(-1, 1, (2, 1, 4, 4, 3)), jnp.float32),
             "actions": jnp.zeros((2, 1, 3)), "rel_t": jnp.zeros((2, 1))}
    key = jax.random.PRNGKey(3)
    setup = stage1.Stage1Setup(mc, pixel_tokenizer(), dataclasses.replace(S1, context_noise_max=0.5))
    stage1.train_step(stage1.init_state({"w": jnp.ones((2,))}), batch, key, None, setup)
    kenc, kloss = jax.random.split(key)
    ctx, goals = stage1.encode_batch(batch, None, pixel_tokenizer(), kenc)
    x_cond = stage1.flatten_goals(ctx, goals, batch["actions"], batch["rel_t"])[0]
    want_x, want_level = stage1.noise_context(jax.random.split(kloss)[1], x_cond, 0.5)
    assert seen and float(jnp.min(want_level)) > 0
    for got_x, got_level in seen:
        np.testing.assert_array_equal(got_level, want_level)
        np.testing.assert_array_equal(got_x, want_x)


def test_stage1_loss_draws_every_diffusion_step_uniformly(monkeypatch):
    """t ~ U{0, …, K−1} per row, t = 0 (the decoder-likelihood term) and K−1 included."""
    seen, training_losses = [], stage1.D.training_losses
    monkeypatch.setattr(stage1.D, "training_losses", lambda fn, s, x, i, noise: seen.append(i) or training_losses(fn, s, x, i, noise))
    mc = cdit.CDiTConfig(input_size=4, in_channels=4, hidden_size=32, depth=1, num_heads=2, context_size=1)
    n, s = 512, stage1.D.make_schedule("4")  # 4 respaced steps
    x = jnp.zeros((n, 4, 4, 4))
    stage1.loss_fn(cdit.init(jax.random.PRNGKey(0), mc), mc, s, x[:, None], x, jnp.zeros((n, 3)), jnp.zeros((n,)),
                   jax.random.PRNGKey(1))
    counts = np.bincount(np.asarray(seen[0]), minlength=5)
    assert counts[4] == 0 and all(96 <= c <= 160 for c in counts[:4]), counts  # 128 each expected


# ============================================================================ ACC
@pytest.fixture(scope="module")
def demo_acc():
    """The shipped demo Stage I model, two ACC samples (4 context frames, 2 future frames) from the
    built-in world, the LPIPS loss with the fixture AlexNet, the demo's LoRA shape."""
    base, _ = load_model(DEMO_STAGE1)
    cfg = yaml.safe_load((ROOT / "mwmjax" / "configs" / "demo_acc.yaml").read_text())
    cfg["data"]["sim"] = {"seed": 5, "num_traj": 2, "traj_len": 40}
    ds, spec = C.dataset(C.load_config(cfg).data, "train")
    builder = AccSamples(spec, context_size=base.cfg.context_size, num_future=2, window=4)
    idx = builder.index(ds)
    rng = np.random.default_rng(0)
    samples = [builder.sample(ds, idx[j], rng) for j in (0, len(idx) // 2)]
    batch = {k: jnp.asarray(np.stack([s[k] for s in samples])) for k in ("obs", "targets", "rel_t")}
    batch["actions"] = jnp.asarray(np.stack([s["deltas"] for s in samples]))
    fx = Path(__file__).parent / "fixtures"
    lp, lc = load_lpips("alex", fx / "alexnet_features_random.pth", fx / "lpips_alex_lin_v0.1.pth")
    c = acc.ACCConfig(loss="lpips", lr=3e-4, lora=lora.LoRAConfig(r=16, alpha=4, dropout=0.0))
    step = acc.make_acc_step(acc.ACCSetup(base.cfg, base.tok_cfg, c, lc), donate=False)
    state = acc.init_state(jax.random.PRNGKey(1), base.params, c)
    frozen = acc.Frozen(base.params, base.tok_params, lp)
    return step, state, batch, frozen, c


@pytest.mark.parametrize("seed", [1000, 1001])  # k = 2 (t = 300) and k = 8 (t = 900, the subset's top)
def test_acc_steps_lower_the_acc_loss(demo_acc, seed):
    """Four ACC updates on one batch with one key (so one truncation index and one set of start
    noises: a deterministic objective) lower that loss by at least 10 %. Measured 0.050 -> 0.040
    (k = 2) and 0.124 -> 0.096 (k = 8); with the update's sign flipped the loss rises instead."""
    step, state, batch, frozen, c = demo_acc
    key = jax.random.PRNGKey(seed)
    losses = []
    for _ in range(5):
        state, m = step(state, batch, key, frozen)
        losses.append(float(m["loss"]))
    assert int(m["k"]) == int(acc.truncation_index(jax.random.split(key, 3)[0], c.schedule().num_steps))
    assert losses[-1] < 0.9 * losses[0], losses


def test_acc_step_reports_its_metrics_and_reads_every_setting_from_hypers(demo_acc):
    """Hypers passed to the compiled ACC step replace the config's values (one compiled step
    serves a sweep): the config's own values give the same update, lr 0 leaves the adapters, a
    weight decay or a clip norm changes the update, and the LoRA scale α/r changes the loss of
    adapters that are no longer zero."""
    step, state, batch, frozen, c = demo_acc
    key = jax.random.PRNGKey(1000)
    new, m = step(state, batch, key, frozen)
    assert set(m) == {"loss", "latent_mse", "k", "grad_norm", "lr"} and float(m["lr"]) == pytest.approx(c.lr)
    assert float(m["grad_norm"]) > 0 and float(m["latent_mse"]) > 0
    h = c.hypers()
    assert _same(step(state, batch, key, frozen, h)[0]["lora"], new["lora"])
    still, m0 = step(state, batch, key, frozen, dataclasses.replace(h, lr=np.float32(0.0)))
    assert float(m0["lr"]) == 0.0 and _same(still["lora"], state["lora"])
    for change in ({"weight_decay": np.float32(0.5)}, {"clip_norm": np.float32(1e-9)}):
        other, _ = step(state, batch, key, frozen, dataclasses.replace(h, **change))
        assert not _same(other["lora"], new["lora"]), change
    _, m1 = step(new, batch, key, frozen, h)
    _, m2 = step(new, batch, key, frozen, dataclasses.replace(h, lora_scale=np.float32(4 * h.lora_scale)))
    assert float(m1["loss"]) != float(m2["loss"])


def test_acc_hypers_carry_each_setting_in_its_own_field():
    c = acc.ACCConfig(lr=1e-3, weight_decay=0.02, clip_norm=5.0, lora=lora.LoRAConfig(r=8, alpha=2))
    h = c.hypers()
    assert (h.lr, h.weight_decay, h.clip_norm, h.lora_scale) == (np.float32(1e-3), np.float32(0.02), 5.0, np.float32(0.25))
    assert all(isinstance(v, np.float32) for v in (h.lr, h.weight_decay, h.clip_norm, h.lora_scale))
    assert dataclasses.replace(c, clip_norm=None).hypers().clip_norm == np.inf  # no clipping


# ============================================================================ the truncation index
# χ² critical values at p = 1e-4 for K − 1 degrees of freedom (a fixed-key test: it fails only if
# the draw is not uniform, or on a 1-in-10⁴ unlucky change of the PRNG).
CHI2_1E4 = {4: 23.51, 8: 31.83}


@pytest.mark.parametrize("num_steps", [5, 9])  # the DDIM-5 subset, and MWM's {100, …, 900}
def test_truncation_index_is_uniform_over_the_subset(num_steps):
    n = 9000
    ks = np.asarray(jax.vmap(lambda k: acc.truncation_index(k, num_steps))(jax.random.split(jax.random.PRNGKey(0), n)))
    assert ks.dtype.kind == "i" and ks.min() >= 0 and ks.max() <= num_steps - 1
    counts = np.bincount(ks, minlength=num_steps)
    expected = n / num_steps
    assert counts.min() > 0, counts  # every member of the subset is drawn
    # each count within 5 binomial standard deviations of n/K
    sd = np.sqrt(n * (1 / num_steps) * (1 - 1 / num_steps))
    assert np.all(np.abs(counts - expected) < 5 * sd), counts
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    assert chi2 < CHI2_1E4[num_steps - 1], (chi2, counts)


# ============================================================================ Stage I aids
def test_context_noise_draws_one_level_per_example_within_its_bound():
    x = jnp.zeros((64, 2, 4, 4, 3))
    noisy, level = stage1.noise_context(jax.random.PRNGKey(0), x, 0.5)
    level = np.asarray(level)
    assert level.shape == (64,) and level.min() >= 0 and level.max() <= 0.5 and level.std() > 0.05
    std = np.asarray(noisy).reshape(64, -1).std(axis=1)  # each example's noise has its own std
    np.testing.assert_allclose(std, level, rtol=0.35, atol=0.01)
    same, zero = stage1.noise_context(jax.random.PRNGKey(0), x + 1.0, 0.0)
    np.testing.assert_array_equal(np.asarray(same), 1.0)
    np.testing.assert_array_equal(np.asarray(zero), 0.0)


def test_a_context_noise_run_trains_the_level_embedding_and_needs_a_model_that_has_one(stage1_run):
    mc = dataclasses.replace(MC, context_noise=True)
    cfg = dataclasses.replace(S1, context_noise_max=0.5)
    with pytest.raises(Exception, match="model.context_noise: true"):
        stage1.Stage1Setup(MC, pixel_tokenizer(), cfg)
    with pytest.raises(Exception, match="context_noise_max must be >= 0"):
        dataclasses.replace(S1, context_noise_max=-0.1)
    params = cdit.init(jax.random.PRNGKey(0), mc)
    params = {**params, "final_layer": jax.tree_util.tree_map(lambda a: a + 0.01, params["final_layer"])}
    state = stage1.init_state(params)
    batch = stage1_run["batch"]
    noisy = stage1.make_train_step(stage1.Stage1Setup(mc, pixel_tokenizer(), cfg), donate=False)
    clean = stage1.make_train_step(stage1.Stage1Setup(mc, pixel_tokenizer(), S1), donate=False)
    key = jax.random.PRNGKey(5)
    (a, ma), (_, mb) = noisy(state, batch, key, None), clean(state, batch, key, None)
    assert np.isfinite(float(ma["loss"])) and float(ma["loss"]) != float(mb["loss"])
    moved = lambda s: max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in zip(  # noqa: E731
        jax.tree_util.tree_leaves(s["params"]["ctx_noise_embedder"]),
        jax.tree_util.tree_leaves(state["params"]["ctx_noise_embedder"])))
    assert moved(a) > 0  # the embedding of the level is trained


def test_ema_warmup_follows_the_parameters_early_and_the_configured_decay_late(stage1_run):
    """With warm-up the decay after n updates is min(d, (1 + n)/(10 + n)): 2/11 after the first."""
    assert float(stage1.ema_decay_at(0.999, 1, True)) == pytest.approx(2 / 11)
    assert float(stage1.ema_decay_at(0.999, 10**6, True)) == pytest.approx(0.999)
    assert stage1.ema_decay_at(0.999, 1, False) == 0.999
    cfg = dataclasses.replace(S1, ema_warmup=True, ema_decay=0.999)
    step = stage1.make_train_step(stage1.Stage1Setup(MC, pixel_tokenizer(), cfg), donate=False)
    state, _ = stage1_run["first"]
    state = {**state, "ema": jax.tree_util.tree_map(lambda p: p + 1.0, state["params"])}
    new, _ = step(state, stage1_run["batch"], jax.random.PRNGKey(3), None)
    d = min(0.999, (1 + int(new["opt"].step)) / (10 + int(new["opt"].step)))
    for e0, p1, e1 in zip(*(jax.tree_util.tree_leaves(t) for t in (state["ema"], new["params"], new["ema"]))):
        np.testing.assert_allclose(np.asarray(e1), d * np.asarray(e0) + (1 - d) * np.asarray(p1), rtol=0, atol=1e-6)
