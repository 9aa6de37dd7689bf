"""AdamW (torch parity), clipping, schedules, EMA and sub-tree helpers of mwmjax.optim."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mwmjax import optim
from mwmjax.optim import AdamWConfig, adamw_init, adamw_update

N_STEPS, N_LEAVES = 6, 3


@pytest.fixture(scope="module")
def adamw_fx(fixtures):
    return dict(np.load(fixtures / "adamw_torch.npz"))


def _cfg(h):
    lr, b1, b2, eps, wd, clip = (float(x) for x in h)
    return AdamWConfig(lr=lr, b1=b1, b2=b2, eps=eps, weight_decay=wd, clip_norm=clip)


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize("setting", ["a", "b"])
def test_adamw_matches_torch_every_step(adamw_fx, setting, jit):
    d = adamw_fx
    cfg = _cfg(d[f"{setting}/hparams"])
    params = {f"p{i}": jnp.asarray(d[f"p0_{i}"]) for i in range(N_LEAVES)}
    state = adamw_init(params)
    update = jax.jit(adamw_update, static_argnums=3) if jit else adamw_update
    for k in range(N_STEPS):
        grads = {f"p{i}": jnp.asarray(d[f"grad_{k}_{i}"]) for i in range(N_LEAVES)}
        params, state, stats = update(grads, state, params, cfg)
        np.testing.assert_allclose(float(stats["grad_norm"]), d[f"{setting}/gradnorm_{k}"], rtol=1e-6)
        for i in range(N_LEAVES):
            np.testing.assert_allclose(np.asarray(params[f"p{i}"]), d[f"{setting}/p_{k}_{i}"], rtol=0, atol=1e-6,
                                       err_msg=f"setting {setting} step {k} leaf {i}")
    assert int(state.step) == N_STEPS


def _numpy_torch_adamw(params, grads_seq, cfg):
    """torch.optim.AdamW's single-tensor maths after clip_grad_norm_, in float32 numpy with the
    scalars (bias corrections, step size) in float64 as torch computes them."""
    f = np.float32
    p = [x.astype(f).copy() for x in params]
    m = [np.zeros_like(x) for x in p]
    v = [np.zeros_like(x) for x in p]
    for t, grads in enumerate(grads_seq, start=1):
        if cfg.clip_norm is not None:
            tot = np.sqrt(sum(float(np.sum(g.astype(np.float64) ** 2)) for g in grads))
            coef = f(min(cfg.clip_norm / (tot + 1e-6), 1.0))
            grads = [g * coef for g in grads]
        ss = cfg.lr / (1 - cfg.b1 ** t)
        bc2s = (1 - cfg.b2 ** t) ** 0.5
        for i, g in enumerate(grads):
            p[i] = p[i] * f(1 - cfg.lr * cfg.weight_decay)
            m[i] = m[i] + f(1 - cfg.b1) * (g - m[i])
            v[i] = v[i] * f(cfg.b2) + f(1 - cfg.b2) * g * g
            p[i] = p[i] - f(ss) * (m[i] / (np.sqrt(v[i]) / f(bc2s) + f(cfg.eps)))
    return p


def test_adamw_matches_independent_numpy_over_many_steps():
    rng = np.random.default_rng(1)
    shapes = [(7, 5), (3,), (2, 3, 4)]
    params = [rng.normal(size=s).astype(np.float32) for s in shapes]
    grads_seq = [[(rng.normal(size=s) * rng.choice([0.01, 1.0, 30.0])).astype(np.float32) for s in shapes]
                 for _ in range(40)]
    cfg = AdamWConfig(lr=3e-3, b1=0.85, b2=0.995, eps=1e-7, weight_decay=0.05, clip_norm=5.0)
    expected = _numpy_torch_adamw(params, grads_seq, cfg)
    p = [jnp.asarray(x) for x in params]
    state = adamw_init(p)
    for grads in grads_seq:
        p, state, _ = adamw_update([jnp.asarray(g) for g in grads], state, p, cfg)
    for got, want in zip(p, expected):
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=2e-6)


def test_adamw_state_layout_and_traced_lr():
    params = {"w": jnp.ones((3, 2), jnp.bfloat16), "b": {"c": jnp.zeros((2,), jnp.float32)}}
    state = adamw_init(params)
    assert state.step.dtype == jnp.int32 and state.step.shape == ()
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves((state.mu, state.nu)))
    assert jax.tree_util.tree_structure(state.mu) == jax.tree_util.tree_structure(params)
    grads = jax.tree_util.tree_map(lambda x: jnp.full(x.shape, 0.5, x.dtype), params)
    cfg = AdamWConfig(lr=1e-2)
    a, sa, _ = adamw_update(grads, state, params, cfg)
    upd = jax.jit(lambda g, s, p, lr: adamw_update(g, s, p, cfg, lr=lr))
    b, sb, stats = upd(grads, state, params, jnp.float32(1e-2))
    assert a["w"].dtype == jnp.bfloat16 and b["w"].dtype == jnp.bfloat16
    for x, y in zip(jax.tree_util.tree_leaves((a, sa)), jax.tree_util.tree_leaves((b, sb))):
        np.testing.assert_allclose(np.asarray(x, np.float32), np.asarray(y, np.float32), rtol=1e-6, atol=1e-7)
    # A different traced lr changes the step without recompiling the config.
    c, _, stats2 = upd(grads, state, params, jnp.float32(2e-2))
    assert float(stats2["lr"]) == pytest.approx(2e-2)
    assert not np.allclose(np.asarray(c["b"]["c"]), np.asarray(b["b"]["c"]))


def test_zero_grads_without_decay_leave_params_fixed_and_decay_alone_scales():
    params = {"w": jnp.asarray(np.random.default_rng(0).normal(size=(4, 4)), jnp.float32)}
    zeros = {"w": jnp.zeros((4, 4), jnp.float32)}
    state = adamw_init(params)
    p = params
    for _ in range(3):
        p, state, stats = adamw_update(zeros, state, p, AdamWConfig(lr=0.1, weight_decay=0.0, clip_norm=1.0))
    np.testing.assert_array_equal(np.asarray(p["w"]), np.asarray(params["w"]))
    assert float(stats["grad_norm"]) == 0.0
    q, _, _ = adamw_update(zeros, adamw_init(params), params, AdamWConfig(lr=0.1, weight_decay=0.5))
    np.testing.assert_allclose(np.asarray(q["w"]), np.asarray(params["w"]) * (1 - 0.05), rtol=1e-6)


def test_first_step_is_sign_times_lr():
    # With bias correction the first Adam step is lr·g/(|g| + eps·…) ≈ lr·sign(g).
    g = jnp.asarray([3.0, -0.2, 1e-3])
    p, _, _ = adamw_update({"x": g}, adamw_init({"x": jnp.zeros(3)}), {"x": jnp.zeros(3)},
                           AdamWConfig(lr=0.01, weight_decay=0.0))
    np.testing.assert_allclose(np.asarray(p["x"]), -0.01 * np.sign(np.asarray(g)), rtol=1e-4)


# ---------------------------------------------------------------------------- clipping
# XLA on CPU flushes float32 subnormals to zero, so the strategies leave them out.
_leaf = arrays(np.float32, st.integers(1, 6), elements=st.floats(-100, 100, width=32, allow_subnormal=False))


@settings(max_examples=40, deadline=None)
@given(st.lists(_leaf, min_size=1, max_size=4), st.floats(0.01, 50.0))
def test_clipping_never_increases_norm(leaves, max_norm):
    tree = [jnp.asarray(x) for x in leaves]
    clipped, norm = optim.clip_by_global_norm(tree, max_norm)
    np.testing.assert_allclose(float(norm), np.sqrt(sum(np.sum(x.astype(np.float64) ** 2) for x in leaves)),
                               rtol=1e-5, atol=1e-6)
    new = float(optim.global_norm(clipped))
    assert new <= float(norm) * (1 + 1e-6) + 1e-12
    assert new <= max_norm * (1 + 1e-5)
    if float(norm) > 2 * max_norm:  # torch's coefficient max_norm / (norm + 1e-6)
        np.testing.assert_allclose(new, max_norm * float(norm) / (float(norm) + 1e-6), rtol=1e-5)
    for c, x in zip(clipped, leaves):
        assert np.all(np.abs(np.asarray(c)) <= np.abs(x))


@settings(max_examples=40, deadline=None)
@given(st.lists(_leaf, min_size=1, max_size=4))
def test_clipping_leaves_small_norm_grads_unchanged(leaves):
    tree = [jnp.asarray(x) for x in leaves]
    norm = float(optim.global_norm(tree))
    clipped, _ = optim.clip_by_global_norm(tree, 2 * norm + 1e-3)
    for c, x in zip(clipped, leaves):
        np.testing.assert_array_equal(np.asarray(c), x)


def test_global_norm_of_empty_tree_is_zero():
    assert float(optim.global_norm({})) == 0.0


# ---------------------------------------------------------------------------- schedules
def test_schedule_endpoints_and_shape():
    base, final, warm, total = 1e-3, 1e-5, 10, 110
    f = lambda s: float(optim.warmup_cosine(s, base, warm, total, final))
    assert f(0) == 0.0
    assert f(5) == pytest.approx(base / 2)
    assert f(warm) == pytest.approx(base)
    assert f((warm + total) // 2) == pytest.approx((base + final) / 2)
    assert f(total) == pytest.approx(final)
    assert f(10 * total) == pytest.approx(final)
    vals = [f(s) for s in range(warm, total + 1)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))
    assert float(optim.warmup_cosine(0, base, 0, total, final)) == pytest.approx(base)
    assert float(optim.warmup_constant(0, base, 4)) == 0.0
    assert float(optim.warmup_constant(2, base, 4)) == pytest.approx(base / 2)
    assert float(optim.warmup_constant(4, base, 4)) == pytest.approx(base)
    assert float(optim.warmup_constant(400, base, 4)) == pytest.approx(base)
    assert float(optim.warmup_constant(0, base, 0)) == pytest.approx(base)
    assert float(optim.constant(123, base)) == pytest.approx(base)
    traced = jax.jit(lambda s: optim.warmup_cosine(s, base, warm, total, final))
    assert float(traced(jnp.int32(warm))) == pytest.approx(base)
    assert traced(jnp.int32(3)).dtype == jnp.float32


# ---------------------------------------------------------------------------- EMA
@settings(max_examples=25, deadline=None)
@given(arrays(np.float32, (3, 2), elements=st.floats(-10, 10, width=32, allow_subnormal=False)),
       arrays(np.float32, (3, 2), elements=st.floats(-10, 10, width=32, allow_subnormal=False)),
       st.floats(0.0, 1.0))
def test_ema_laws(e, p, decay):
    ema, params = {"w": jnp.asarray(e)}, {"w": jnp.asarray(p)}
    np.testing.assert_array_equal(np.asarray(optim.ema_update(ema, params, 0.0)["w"]), p)
    np.testing.assert_array_equal(np.asarray(optim.ema_update(ema, params, 1.0)["w"]), e)
    got = np.asarray(optim.ema_update(ema, params, decay)["w"])
    np.testing.assert_allclose(got, decay * e.astype(np.float64) + (1 - decay) * p, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------- sub-trees
def test_select_merge_train_only_the_subtree():
    params = {"blocks": {"0": {"lora_A": jnp.ones((2, 2)), "kernel": jnp.ones((2, 2))}},
              "final": {"kernel": jnp.ones(3), "lora_B": jnp.zeros(3)}}
    mask = {"blocks": {"0": {"lora_A": True, "kernel": False}}, "final": {"kernel": False, "lora_B": True}}
    sub = optim.select(params, mask)
    assert sorted(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x.shape, sub))) == [2, 2, 3]
    assert "kernel" not in sub["blocks"]["0"] and "kernel" not in sub["final"]
    assert optim.select(params, None) is params
    assert optim.select(params, {"final": True}) == {"final": params["final"]}
    state = adamw_init(sub)
    grads = jax.tree_util.tree_map(jnp.ones_like, sub)
    new_sub, state, _ = adamw_update(grads, state, sub, AdamWConfig(lr=0.1))
    merged = optim.merge(params, new_sub)
    assert merged["blocks"]["0"]["kernel"] is params["blocks"]["0"]["kernel"]
    assert merged["final"]["kernel"] is params["final"]["kernel"]
    assert not np.allclose(np.asarray(merged["final"]["lora_B"]), 0.0)
    assert jax.tree_util.tree_structure(merged) == jax.tree_util.tree_structure(params)
