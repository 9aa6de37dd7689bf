"""Diffusion maths against NWM's create_diffusion (diffusion_nwm.npz) and its laws."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwmjax import cdit
from mwmjax import diffusion as D
from mwmjax.checkpoints.nwm import load_nwm
from mwmjax.errors import MWMError

RESPACINGS = ["250", "25", "5", "ddim10", "10,15,20"]


def nhwc(a):
    return np.moveaxis(a, -3, -1)


def nchw(a):
    return np.moveaxis(np.asarray(a), -1, -3)


@pytest.fixture(scope="module")
def ref(fixtures):
    return dict(np.load(fixtures / "diffusion_nwm.npz"))


@pytest.fixture(scope="module")
def denoiser(fixtures):
    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", num_heads=4)
    io = np.load(fixtures / "cdit_io.npz")
    y, xc, rel_t = io["y"], nhwc(io["x_cond"]), io["rel_t"]
    return lambda x, t: cdit.apply(params, cfg, x, t, y, xc, rel_t)


@pytest.mark.parametrize("r", RESPACINGS)
def test_schedule_arrays(ref, r):
    k = r.replace(",", "_")
    a = D.schedule_arrays(D.kept_steps(r))
    np.testing.assert_array_equal(a["timestep_map"], ref[f"{k}/timestep_map"])
    for name in ("betas", "alphas_cumprod", "posterior_log_variance_clipped"):
        np.testing.assert_allclose(a[name], ref[f"{k}/{name}"], rtol=0, atol=1e-12)
    s = D.make_schedule(r)
    np.testing.assert_array_equal(np.asarray(s.timestep_map), ref[f"{k}/timestep_map"])


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddim_loop_every_step(ref, denoiser, r):
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    x, (samples, x0s) = jax.jit(lambda z: D.ddim_sample(denoiser, s, z, return_all=True))(nhwc(ref["z"]))
    np.testing.assert_allclose(nchw(x0s), ref[f"{k}/ddim_pred_xstart"], rtol=1e-4, atol=1e-3 if s.num_steps > 25 else 1e-4)
    np.testing.assert_allclose(nchw(samples), ref[f"{k}/ddim_samples"], rtol=1e-4, atol=1e-3 if s.num_steps > 25 else 1e-4)
    np.testing.assert_allclose(nchw(x), ref[f"{k}/ddim_samples"][-1], atol=1e-3)


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddim_first_step_one_step_tolerance(ref, denoiser, r):
    """The top step at one-step tolerance. x̂0 = a·x_t − b·ε with a, b up to ~157 at the top, so
    x̂0 is compared through the ε it implies (a float32 ulp of ε becomes 1e-4 of x̂0)."""
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    a = D.schedule_arrays(D.kept_steps(r))
    z = nhwc(ref["z"])
    top = s.num_steps - 1
    out = denoiser(z, jnp.full((3,), s.timestep_map[top]))
    x1, x0 = D.ddim_step(s, out, z, top)
    ca = np.float32(a["sqrt_recip_alphas_cumprod"][top])
    cb = np.float32(a["sqrt_recipm1_alphas_cumprod"][top])
    eps_ref = (ca * z - nhwc(ref[f"{k}/ddim_pred_xstart"][0])) / cb
    np.testing.assert_allclose(np.asarray(out[..., :4]), eps_ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(nchw(x0), ref[f"{k}/ddim_pred_xstart"][0], rtol=1e-4, atol=1e-5 * cb)
    np.testing.assert_allclose(nchw(x1), ref[f"{k}/ddim_samples"][0], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddim_eta05_step(ref, denoiser, r):
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    z = nhwc(ref["z"])
    top = s.num_steps - 1
    out, _ = D.ddim_step(s, denoiser(z, jnp.full((3,), s.timestep_map[top])), z, top, eta=0.5,
                         noise=nhwc(ref[f"{k}/ddim_eta05_step_noise"]))
    np.testing.assert_allclose(nchw(out), ref[f"{k}/ddim_eta05_step_sample"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddpm_loop_with_recorded_noise(ref, denoiser, r):
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    x = jax.jit(lambda z, n: D.ddpm_sample(denoiser, s, z, noise=n))(nhwc(ref["z"]), nhwc(ref[f"{k}/ddpm_noise"]))
    np.testing.assert_allclose(nchw(x), ref[f"{k}/ddpm_final"], atol=1e-3)


# ---------------------------------------------------------------------------- near-ideal denoiser
# diffusion_nwm_unit.npz: the same samplers driven by model(x, t) = [√(1−ᾱ_t)·x + δ·ε_cdit, v_cdit]
# (the Bayes-optimal ε for unit-Gaussian data plus a small CDiT term, the CDiT's variance channels
# as they are), so every sample and x̂0 is O(1) and absolute tolerances mean something.
@pytest.fixture(scope="module")
def unit(fixtures):
    return dict(np.load(fixtures / "diffusion_nwm_unit.npz"))


@pytest.fixture(scope="module")
def unit_denoiser(fixtures, unit):
    params, cfg = load_nwm(fixtures / "cdit_nwm.pth.tar", which="ema", num_heads=4)
    io = np.load(fixtures / "cdit_io.npz")
    y, xc, rel_t = io["y"], nhwc(io["x_cond"]), io["rel_t"]
    root = jnp.asarray(np.sqrt(1.0 - np.cumprod(1.0 - D.linear_betas(1000))), jnp.float32)  # √(1−ᾱ_t), original t
    delta = float(unit["delta"])

    def fn(x, t):
        out = cdit.apply(params, cfg, x, t, y, xc, rel_t)
        return jnp.concatenate([root[t].reshape(-1, 1, 1, 1) * x + delta * out[..., :4], out[..., 4:]], axis=-1)

    return fn


def _x0_atol(s: D.Schedule) -> np.ndarray:
    """Per-step tolerance of x̂0 = a·x_t − b·ε with a = √(1/ᾱ), b = √(1/ᾱ − 1): at the top step
    a ≈ b ≈ 157, so x̂0 is the difference of two O(500) float32 products, and the float32
    rounding of x_t and ε (~1e-7 each) comes back ×157 — about 1e-4 there, 1e-5 where ᾱ ≈ 1."""
    return 1e-5 + 6e-7 * np.asarray(s.sqrt_recip_alphas_cumprod)[::-1]


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddim_loop_every_step_unit_scale(unit, unit_denoiser, r):
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    x, (samples, x0s) = jax.jit(lambda z: D.ddim_sample(unit_denoiser, s, z, return_all=True))(nhwc(unit["z"]))
    assert np.abs(unit[f"{k}/ddim_pred_xstart"]).max() < 10  # O(1): absolute tolerances are meaningful
    np.testing.assert_allclose(nchw(samples), unit[f"{k}/ddim_samples"], rtol=0, atol=1e-5)
    err = np.abs(nchw(x0s) - unit[f"{k}/ddim_pred_xstart"]).max(axis=(1, 2, 3, 4))  # per loop step, top first
    tol = _x0_atol(s)
    assert np.all(err <= tol), f"x̂0 off at loop steps {np.flatnonzero(err > tol)}: {err[err > tol]} > {tol[err > tol]}"
    np.testing.assert_allclose(nchw(x), unit[f"{k}/ddim_samples"][-1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("r", RESPACINGS)
def test_ddpm_loop_and_eta05_step_unit_scale(unit, unit_denoiser, r):
    k = r.replace(",", "_")
    s = D.make_schedule(r)
    z = nhwc(unit["z"])
    x = jax.jit(lambda z, n: D.ddpm_sample(unit_denoiser, s, z, noise=n))(z, nhwc(unit[f"{k}/ddpm_noise"]))
    np.testing.assert_allclose(nchw(x), unit[f"{k}/ddpm_final"], rtol=0, atol=1e-5)
    top = s.num_steps - 1
    out, _ = D.ddim_step(s, unit_denoiser(z, jnp.full((3,), s.timestep_map[top])), z, top, eta=0.5,
                         noise=nhwc(unit[f"{k}/ddim_eta05_step_noise"]))
    np.testing.assert_allclose(nchw(out), unit[f"{k}/ddim_eta05_step_sample"], rtol=0, atol=1e-5)


def test_training_losses(ref, denoiser):
    s = D.make_schedule(None)
    out = D.training_losses(denoiser, s, nhwc(ref["train/x_start"]), ref["train/t"], nhwc(ref["train/noise"]))
    for name in ("loss", "mse", "vb"):
        np.testing.assert_allclose(np.asarray(out[name]), ref[f"train/{name}"], rtol=1e-4, atol=1e-5)


def test_vb_gradient_reaches_only_variance():
    s = D.make_schedule(None)
    x0 = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 4, 3))
    noise = jax.random.normal(jax.random.PRNGKey(1), x0.shape)

    def vb_of(w):
        return D.training_losses(lambda x, t: jnp.concatenate([x * w[:3], 0.1 * x * w[3:]], -1), s, x0, jnp.array([10, 500]), noise)["vb"].sum()

    g = jax.grad(vb_of)(jnp.ones((6,)))
    assert np.all(np.asarray(g[:3]) == 0) and np.any(np.asarray(g[3:]) != 0)


def test_ddim_defaults_to_eta_zero():
    """Without eta the DDIM step is deterministic: the η=0 update, and noise then changes nothing."""
    s = D.make_schedule("25")
    k0, k1, k2 = jax.random.split(jax.random.PRNGKey(3), 3)
    x0, x_t, noise = (jax.random.normal(k, (2, 4, 4, 3)) for k in (k0, k1, k2))
    i = jnp.array(12)
    plain = D.ddim_step_from_x0(s, x0, x_t, i, noise=noise)
    np.testing.assert_array_equal(plain, D.ddim_step_from_x0(s, x0, x_t, i, 0.0))
    assert not np.allclose(plain, D.ddim_step_from_x0(s, x0, x_t, i, 1.0, noise))


def test_traced_stop_single_compile():
    s = D.make_schedule("ddim5")
    traces = []

    @jax.jit
    def run(z, stop):
        traces.append(1)
        return D.ddim_sample(lambda x, t: jnp.concatenate([0.1 * x, 0 * x], -1), s, z, stop=stop)

    z = jnp.ones((1, 2, 2, 1))
    outs = [run(z, k) for k in range(5)]
    assert len(traces) == 1
    # stopping later (higher index) leaves the state noisier: the chain is monotone here
    assert not np.allclose(outs[0], outs[4])
    x = z
    for i in (4, 3, 2):  # an eager loop over the same three steps
        x, _ = D.ddim_step(s, jnp.concatenate([0.1 * x, 0 * x], -1), x, i)
    np.testing.assert_allclose(outs[2], x, rtol=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 60), min_size=1, max_size=4), st.sampled_from([1000, 500, 100]))
def test_space_timesteps_laws(counts, T):
    if sum(counts) > T or any(c > T // len(counts) for c in counts):
        return
    kept = D.space_timesteps(T, ",".join(map(str, counts)))
    assert kept == sorted(set(kept)) and kept[0] == 0 and kept[-1] < T
    assert len(kept) <= sum(counts)
    a = D.schedule_arrays(kept, T)
    # respacing preserves the kept cumulative alphas of the original process
    full = np.cumprod(1 - D.linear_betas(T))
    np.testing.assert_allclose(a["alphas_cumprod"], full[kept], rtol=1e-10)
    assert np.all((a["betas"] > 0) & (a["betas"] < 1))


def test_space_timesteps_values():
    """IDDPM's respacing on hand-worked cases: "ddimN" takes the first integer stride giving N
    steps (stride 1 included); a section of `size` steps keeps `count` of them at a stride of
    (size − 1)/(count − 1), all of them when count == size, and cannot keep more."""
    assert D.space_timesteps(1000, "ddim5") == [0, 200, 400, 600, 800]
    assert D.space_timesteps(1000, "ddim1000") == list(range(1000))
    assert D.space_timesteps(100, "2") == [0, 99]
    assert D.space_timesteps(100, "1") == [0]
    assert D.space_timesteps(10, "10") == list(range(10))
    assert D.space_timesteps(10, "3,2") == [0, 2, 4, 5, 9]
    with pytest.raises(ValueError, match="cannot divide a section of 10 steps into 11"):
        D.space_timesteps(10, "11")


def test_schedule_defaults_sizes_and_validation():
    """Defaults are NWM's (1000 training steps, create_diffusion("250")); None and "" keep every
    step; the process follows num_steps; kept steps outside [0, num_steps) are refused; with two
    kept steps the first posterior log-variance is the second's, as with more."""
    assert D.linear_betas().shape == (1000,)
    assert D.kept_steps() == D.space_timesteps(1000, "250") and len(D.kept_steps()) == 250
    assert D.make_schedule().num_steps == 250
    assert D.kept_steps("", 20) == D.kept_steps(None, 20) == list(range(20))
    s500 = D.make_schedule("ddim5", 500)
    np.testing.assert_allclose(s500.alphas_cumprod, np.cumprod(1 - D.linear_betas(500))[[0, 100, 200, 300, 400]], rtol=1e-6)
    np.testing.assert_allclose(D.schedule_from_steps([0, 100]).alphas_cumprod,
                               np.cumprod(1 - D.linear_betas(1000))[[0, 100]], rtol=1e-6)
    for kept in ([], [-1, 3], [0, 500]):
        with pytest.raises(ValueError, match=r"kept steps must lie in \[0, 500\)"):
            D.schedule_arrays(kept, 500)
    a = D.schedule_arrays([0, 500])
    np.testing.assert_allclose(a["posterior_log_variance_clipped"], np.log(a["posterior_variance"][[1, 1]]), rtol=1e-12)


def test_one_step_maths_keeps_a_low_precision_dtype():
    s = D.make_schedule("ddim5")
    x = jnp.ones((2, 2, 2, 1), jnp.bfloat16)
    i = jnp.asarray([1, 3])
    assert D.q_sample(s, x, i, x).dtype == jnp.bfloat16
    assert D.predict_xstart(s, x, i, x).dtype == jnp.bfloat16


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 999), st.floats(-3, 3))
def test_xstart_eps_inverse(i, scale):
    s = D.make_schedule(None)
    x0 = scale * jnp.ones((1, 2, 2, 1))
    eps = jnp.full((1, 2, 2, 1), 0.3)
    xt = D.q_sample(s, x0, jnp.array([i]), eps)
    np.testing.assert_allclose(D.predict_xstart(s, xt, jnp.array([i]), eps), x0, rtol=2e-3, atol=2e-3)


def test_ddim_sample_and_ddpm_sample_hand_the_loop_their_kind_eta_bounds_and_noise():
    """The two wrappers are `sample` with their kind, η, bounds and per-step noise: given noise is
    used as it is, and a key draws the (K, B, ...) noise `normal(key, (K,) + x.shape)`."""
    s = D.make_schedule("ddim10")
    fn = lambda x, t: jnp.concatenate([0.3 * x + 1e-3 * t[:, None, None, None], 0.1 * x], -1)  # noqa: E731
    z = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 4, 3))
    key = jax.random.PRNGKey(1)
    noise = jax.random.normal(key, (s.num_steps,) + z.shape)
    want = D.sample(fn, s, z, kind="ddim", eta=0.5, noise=noise, start=6, stop=2)
    x = z
    for i in range(6, 1, -1):  # the same steps by hand, loop step j = K − 1 − i drawing noise[j]
        x, _ = D.ddim_step(s, fn(x, jnp.full((2,), s.timestep_map[i])), x, i, 0.5, noise[s.num_steps - 1 - i])
    np.testing.assert_allclose(want, x, rtol=1e-5, atol=1e-6)
    for kw in ({"noise": noise}, {"key": key}):
        np.testing.assert_array_equal(D.ddim_sample(fn, s, z, eta=0.5, start=6, stop=2, **kw), want)
    assert not np.allclose(want, D.sample(fn, s, z, kind="ddim", start=6, stop=2))  # η matters
    assert not np.allclose(want, D.sample(fn, s, z, kind="ddim", eta=0.5, noise=noise, stop=2))  # so does start
    want = D.sample(fn, s, z, kind="ddpm", noise=noise)
    assert not np.allclose(want, D.sample(fn, s, z, kind="ddim", eta=1.0, noise=noise))
    for kw in ({"noise": noise}, {"key": key}):
        np.testing.assert_array_equal(D.ddpm_sample(fn, s, z, **kw), want)
    x, (xs, x0s) = D.ddpm_sample(fn, s, z, key=key, return_all=True)
    np.testing.assert_array_equal(x, want)
    assert xs.shape == x0s.shape == (s.num_steps,) + z.shape


def test_discretized_likelihood_edge_bins_start_strictly_beyond_0999():
    """The reference's bins: x < −0.999 takes the open lower tail, x > 0.999 the upper, anything
    else (±0.999 itself included) the bin between x ± 1/255."""
    x = jnp.asarray([-1.0, -0.999, 0.0, 0.999, 1.0], jnp.float32)
    means, log_scales = jnp.full_like(x, 0.2), jnp.full_like(x, -1.0)
    got = np.asarray(D.discretized_gaussian_log_likelihood(x, means, log_scales), np.float64)
    cdf = lambda v: np.asarray(D.approx_standard_normal_cdf(jnp.asarray(v, jnp.float32)), np.float64)  # noqa: E731
    c = (np.asarray(x) - 0.2) * np.exp(1.0)
    plus, minus = cdf(c + np.exp(1.0) / 255), cdf(c - np.exp(1.0) / 255)
    want = np.log(np.maximum(plus - minus, 1e-12))
    want[0], want[-1] = np.log(plus[0]), np.log(1.0 - minus[-1])
    np.testing.assert_allclose(got, want, rtol=2e-4)


def test_sample_defaults_noise_forms_and_bounds():
    """`sample` defaults to deterministic DDIM from the top to 0 and returns x alone; noise may be
    an array or a function of the loop step; traced bounds run the same steps as static ones, an
    empty range (start < stop, as ACC's k = top) returns x_T; stochastic samplers need noise."""
    s = D.make_schedule("ddim10")
    fn = lambda x, t: jnp.concatenate([0.3 * x + 1e-3 * t[:, None, None, None], 0.1 * x], -1)  # noqa: E731
    z = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 4, 3))
    noise = jax.random.normal(jax.random.PRNGKey(1), (s.num_steps,) + z.shape)
    x = D.sample(fn, s, z)
    np.testing.assert_array_equal(x, D.sample(fn, s, z, kind="ddim", eta=0.0, start=s.num_steps - 1, stop=0))
    assert isinstance(x, jax.Array) and x.shape == z.shape
    ddpm = D.sample(fn, s, z, kind="ddpm", noise=noise)
    np.testing.assert_array_equal(D.sample(fn, s, z, kind="ddpm", noise=lambda j: noise[j]), ddpm)
    run = jax.jit(lambda start, stop: D.sample(fn, s, z, start=start, stop=stop))
    np.testing.assert_allclose(run(6, 2), D.sample(fn, s, z, start=6, stop=2), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(run(2, 3), z)
    from_start = jax.jit(lambda start: D.sample(fn, s, z, start=start, stop=2))  # a traced start alone
    np.testing.assert_allclose(from_start(6), D.sample(fn, s, z, start=6, stop=2), rtol=1e-6, atol=1e-6)
    for kw in ({"kind": "ddpm"}, {"kind": "ddim", "eta": 0.5}):
        with pytest.raises(ValueError, match="needs noise"):
            D.sample(fn, s, z, **kw)


def test_p_mean_variance_reports_the_models_eps_and_its_x0():
    s = D.make_schedule("ddim10")
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 4, 3))
    out = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 4, 6))
    i = jnp.asarray([3, 7])
    pm = D.p_mean_variance(s, out, x, i)
    np.testing.assert_array_equal(pm["eps"], out[..., :3])
    np.testing.assert_allclose(pm["pred_xstart"], D.predict_xstart(s, x, i, out[..., :3]), rtol=1e-6)
    assert set(pm) == {"mean", "log_variance", "pred_xstart", "eps"}


def test_trailing_spacing_starts_at_the_last_step_and_nwm_spacing_of_one_is_step_zero():
    from mwmjax.diffusion import SamplerConfig

    assert D.trailing_steps(1) == [999] and D.trailing_steps(2) == [499, 999]
    assert D.trailing_steps(5) == [199, 399, 599, 799, 999] and D.trailing_steps(1000) == list(range(1000))
    assert SamplerConfig("ddim", 1).kept() == [0]  # NWM's "1": not a sampler
    assert SamplerConfig("ddim", 5).kept() == [0, 250, 500, 749, 999]
    with pytest.raises(MWMError, match="trailing"):
        D.trailing_steps(0)


def test_the_one_step_sampler_calls_the_model_once_at_t_999_and_returns_its_x0():
    from mwmjax.diffusion import SamplerConfig

    sampler = SamplerConfig.parse("ddim1-trailing")
    s = sampler.schedule()
    seen = []
    x_T = jnp.ones((2, 4, 4, 1))
    eps = 0.3 * jnp.ones_like(x_T)

    def fn(x, t):
        jax.debug.callback(lambda t: seen.append(np.asarray(t)), t)
        return eps

    out = jax.block_until_ready(D.sample(fn, s, x_T, kind="ddim"))
    assert s.num_steps == 1 and len(seen) == 1 and seen[0].tolist() == [999, 999]
    # one DDIM step to ᾱ_prev = 1 is x̂0 = (x_T − √(1−ᾱ) ε) / √ᾱ at ᾱ = ᾱ_999
    ab = float(np.cumprod(1 - D.linear_betas(1000))[999])
    np.testing.assert_allclose(np.asarray(out), (1.0 - np.sqrt(1 - ab) * 0.3) / np.sqrt(ab), rtol=1e-4)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["ddim", "ddpm"]), st.integers(1, 1000), st.sampled_from([0.0, 0.5, 1.0]),
       st.sampled_from(["nwm", "trailing"]))
def test_a_sampler_reads_back_from_its_text_and_knows_whether_it_draws_noise(kind, steps, eta, spacing):
    from mwmjax.diffusion import SamplerConfig

    s = SamplerConfig(kind, steps, eta, spacing)
    assert SamplerConfig.parse(s.text) == s
    assert s.noisy == (kind == "ddpm" or eta != 0.0)
    assert (s.name == f"{kind.upper()} {steps}") == (spacing == "nwm" and eta == 0.0)


def test_bad_sampler_texts_are_named():
    from mwmjax.diffusion import SamplerConfig

    for bad, words in (("ddim", "ddim1-trailing"), ("dpm5", "ddim5"), ("ddim5:x", "η"), ("ddim5-leading", "ddim5")):
        with pytest.raises(MWMError, match=words):
            SamplerConfig.parse(bad)
    with pytest.raises(MWMError, match="spacing"):
        SamplerConfig("ddim", 5, spacing="leading")


def test_a_sampler_keeps_and_schedules_the_steps_of_a_process_of_any_length():
    """kept / schedule follow `num_steps`, for both spacings (every caller passes 1000)."""
    from mwmjax.diffusion import SamplerConfig

    assert SamplerConfig("ddim", 5).kept(500) == D.kept_steps("5", 500) == [0, 125, 250, 374, 499]
    assert SamplerConfig("ddim", 2, spacing="trailing").kept(100) == D.trailing_steps(2, 100) == [49, 99]
    s = SamplerConfig("ddim", 2, spacing="trailing").schedule(100)
    np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1 - D.linear_betas(100))[[49, 99]], rtol=1e-6)


def test_sampler_texts_read_through_spaces_case_and_one_eta():
    from mwmjax.diffusion import SamplerConfig

    assert SamplerConfig.parse(" DDIM 25 ") == SamplerConfig("ddim", 25)
    assert SamplerConfig.parse("ddim 10 : 0.5") == SamplerConfig("ddim", 10, 0.5)
    # everything after the first ':' is η: a second one makes it no number, whatever precedes it
    with pytest.raises(MWMError, match="η after ':' must be a number"):
        SamplerConfig.parse("ddim10:0.5:0.2")


def test_refused_kept_steps_are_shown_by_their_first_and_last_three():
    with pytest.raises(ValueError, match=re.escape("got [0, 1, 2]...[998, 999, 1000]")):
        D.schedule_arrays(list(range(1001)))
