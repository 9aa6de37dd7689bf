"""The shipped 64x64 world model of the built-in world (mwmjax/assets/world64, the models of
`mwm demo`): Stage I and Stage I + its ACC adapter load, the adapter changes only the adaLN
modulations, and on held-out 1-s jumps both models' 5-step predictions are closer to the truth
than copying the last frame."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax.data.samples import Stage1Samples
from mwmjax.demo.run import shipped_models
from mwmjax.diffusion import SamplerConfig
from mwmjax.model import load_model
from mwmjax.train.config import dataset, load_config

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "mwmjax" / "assets" / "world64" / "stage1.safetensors"
CONFIG = ROOT / "mwmjax" / "configs" / "world64_stage1.yaml"


@pytest.fixture(scope="module")
def shipped():
    return shipped_models()


def test_the_demo_models_are_stage1_and_stage1_with_its_adapter(shipped):
    wm, extra = load_model(MODEL)  # checksum verified
    assert extra["step"] == 12000 and wm.cfg.hidden_size == 192 and wm.tok_cfg.kind == "vae"
    assert wm.cfg == load_config(CONFIG).model
    flat = lambda p: dict((jax.tree_util.keystr(k), np.asarray(v)) for k, v in jax.tree_util.tree_flatten_with_path(p)[0])  # noqa: E731
    base, post, ref = flat(shipped["Stage I"].params), flat(shipped["MWM"].params), flat(wm.params)
    assert all(np.array_equal(base[k], ref[k]) for k in ref)
    changed = sorted(k for k in base if not np.array_equal(base[k], post[k]))
    # LoRA on the adaLN modulation Linears (every block's and the final layer's), merged into the kernels
    assert changed == ["['blocks']['adaLN_modulation']['kernel']", "['final_layer']['adaLN_modulation']['kernel']"]


@pytest.mark.parametrize("name", ["Stage I", "MWM"])
def test_shipped_world64_models_beat_copy_last_on_held_out_one_second_jumps(shipped, name):
    wm = shipped[name]
    cfg = load_config(CONFIG)
    # 16 held-out trajectories (the test operator), one 1-s jump (4 frames at 4 Hz) from each
    test, spec = dataset(cfg.data, "test", num_traj=16)
    b = Stage1Samples(spec, context_size=4, goals_per_obs=1, min_goal_offset=4, max_goal_offset=4, len_traj_pred=8)
    rows = b.index(test)
    per_traj = [rows[rows[:, 0] == i] for i in range(16)]
    rows = np.stack([r[len(r) // 2] for r in per_traj])  # the middle start frame of each
    s = [b.sample(test, r, np.random.default_rng(0)) for r in rows]
    obs, goal = np.stack([x["obs"] for x in s]), np.stack([x["goals"][0] for x in s])
    y, rel_t = np.stack([x["actions"][0] for x in s]), np.stack([x["rel_t"][0] for x in s])

    @jax.jit
    def predict(obs, goal, y, rel_t):
        ctx = wm.encode(obs)
        return ctx[:, -1], wm.encode(goal), wm.predict(ctx, y, rel_t, jax.random.PRNGKey(0), SamplerConfig.parse("ddim5"))

    last, truth, pred = predict(*(jnp.asarray(a) for a in (obs, goal, y, rel_t)))
    err = lambda a: np.asarray(jnp.mean((a - truth) ** 2, axis=(1, 2, 3)))  # noqa: E731  per-sample latent MSE
    model, copy = err(pred), err(last)
    # measured on these 16: copy 0.86; Stage I 0.55, difference -0.31 (s.e. 0.09); MWM 0.61, -0.24 (s.e. 0.10)
    # (its LPIPS post-training trades latent MSE for perceptual error); each must stay 2 s.e. below 0
    d = model - copy
    assert d.mean() + 2 * d.std(ddof=1) / np.sqrt(len(d)) < 0, (model.mean(), copy.mean())
