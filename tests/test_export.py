"""Portable compiled programs: the planner, a rollout and a training step exported for cpu, cuda
and tpu from this CPU host; the deserialized planner plans as `cem_plan` does, also in a process
where mwmjax cannot be imported; per-platform code paths chosen at lowering."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import cdit, nn
from mwmjax import export as X
from mwmjax.cli import main
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.model import save_model
from mwmjax.planning.cem import cem_plan
from mwmjax.planning.rollout import rollout
from mwmjax.planning.scorers import LPIPSScorer
from mwmjax.tokenizer import pixel_tokenizer
from mwmjax.train import stage1

from models import SERVE_CEM, tiny_model


@pytest.fixture(scope="module")
def planner():
    wm = tiny_model()
    lc = LPIPSConfig("alex")
    scorer = LPIPSScorer(init_lpips(jax.random.PRNGKey(3), lc), lc)
    rng = np.random.default_rng(0)
    e = 2
    args = (rng.uniform(-1, 1, (e, 4, 32, 32, 3)).astype(np.float32), rng.uniform(-1, 1, (e, 32, 32, 3)).astype(np.float32),
            np.asarray(jax.random.split(jax.random.PRNGKey(5), e)))
    exported = X.export_program(X.plan_program(wm, SERVE_CEM, scorer), args)
    return wm, scorer, args, exported


def test_the_planner_exports_for_every_platform_and_plans_as_cem_plan(planner, tmp_path):
    wm, scorer, (ctx, goal, keys), exported = planner
    assert exported.platforms == ("cpu", "cuda", "tpu")
    path = X.save(tmp_path / "plan.jaxexport", exported, X.describe(exported, "plan"))
    got = X.load(path).call(ctx, goal, keys)
    want = cem_plan(wm, wm.encode(jnp.asarray(ctx)), goal, keys, SERVE_CEM, scorer)
    assert sorted(got) == sorted(X.PLAN_OUTPUTS)
    for k in X.PLAN_OUTPUTS:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(getattr(want, k)), rtol=1e-6, atol=1e-6, err_msg=k)
    info = X.info_of(path)
    assert info["platforms"] == ["cpu", "cuda", "tpu"] and info["cuda_attention"] == "xla"  # no cuDNN on this host
    assert info["inputs"][0]["shape"] == [2, 4, 32, 32, 3] and info["bytes"] == path.stat().st_size
    with pytest.raises(MWMError, match="mwm export plan"):
        X.load(tmp_path / "missing.jaxexport")


ROBOT = r"""
import sys
sys.modules["mwmjax"] = None  # the robot has JAX, not mwmjax
import jax, numpy as np
d = np.load(sys.argv[2])
exported = jax.export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
out = exported.call(d["ctx"], d["goal"], d["keys"])
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
"""


def test_a_host_without_mwmjax_runs_the_exported_planner(planner, tmp_path):
    wm, scorer, (ctx, goal, keys), exported = planner
    path = X.save(tmp_path / "plan.jaxexport", exported, {})
    np.savez(tmp_path / "in.npz", ctx=ctx, goal=goal, keys=keys)
    subprocess.run([sys.executable, "-c", ROBOT, str(path), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, timeout=300, cwd=tmp_path)
    got = np.load(tmp_path / "out.npz")
    want = X.load(path).call(ctx, goal, keys)
    for k in X.PLAN_OUTPUTS:
        np.testing.assert_array_equal(got[k], np.asarray(want[k]), err_msg=k)


def test_a_rollout_exports_and_equals_the_library_rollout():
    wm = tiny_model(1)
    rng = np.random.default_rng(1)
    ctx, actions = rng.uniform(-1, 1, (2, 4, 32, 32, 3)).astype(np.float32), (0.3 * rng.normal(size=(2, 3, 3))).astype(np.float32)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(2), 2))
    sampler = SamplerConfig("ddim", 2)
    exported = X.export_program(X.rollout_program(wm, 4 / 128, sampler), (ctx, actions, keys))
    assert exported.platforms == X.PLATFORMS
    got = jax.export.deserialize(exported.serialize()).call(ctx, actions, keys)
    want = wm.decode(rollout(wm, wm.encode(jnp.asarray(ctx)), actions, 4 / 128, keys, sampler))
    assert got.shape == (2, 3, 32, 32, 3)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_a_stage1_training_step_exports_for_every_platform():
    mcfg = cdit.CDiTConfig(input_size=8, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=2)
    setup = stage1.Stage1Setup(mcfg, pixel_tokenizer(), stage1.Stage1Config(batch_size=2))
    state = stage1.init_state(cdit.init(jax.random.PRNGKey(0), mcfg))
    rng = np.random.default_rng(0)
    batch = {"obs": rng.uniform(-1, 1, (2, 2, 8, 8, 3)).astype(np.float32),
             "goals": rng.uniform(-1, 1, (2, 1, 8, 8, 3)).astype(np.float32),
             "actions": rng.normal(size=(2, 1, 3)).astype(np.float32), "rel_t": np.full((2, 1), 1 / 128, np.float32)}
    key = jax.random.PRNGKey(1)
    step = lambda st, b, k: stage1.train_step(st, b, k, None, setup)  # noqa: E731
    exported = X.export_program(step, (state, batch, key))
    assert exported.platforms == X.PLATFORMS
    got_state, got_m = jax.export.deserialize(exported.serialize()).call(state, batch, key)
    want_state, want_m = jax.jit(step)(state, batch, key)
    np.testing.assert_allclose(float(got_m["loss"]), float(want_m["loss"]), rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(got_state), jax.tree_util.tree_leaves(want_state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def _mlir(fn, args, platform: str) -> str:
    return str(X.export_program(fn, args, (platform,)).mlir_module())


def test_per_platform_paths_are_chosen_at_lowering_not_by_the_tracing_host():
    """bf16 convolutions of ≥ 128 channels are per-tap matmuls on the CPU and XLA's convolution
    elsewhere; attention's cuda path on a host without cuDNN is XLA's, with no cuDNN call."""
    x = jnp.zeros((1, 6, 6, nn.CPU_CONV_TAPS_MIN_CHANNELS), jnp.bfloat16)
    p = {"kernel": jnp.zeros((3, 3, nn.CPU_CONV_TAPS_MIN_CHANNELS, 4), jnp.float32)}
    conv = lambda x: nn.conv2d(p, x)  # noqa: E731
    assert "convolution" not in _mlir(conv, (x,), "cpu")
    assert "convolution" in _mlir(conv, (x,), "cuda") and "convolution" in _mlir(conv, (x,), "tpu")
    q = jnp.zeros((1, 4, 2, 8), jnp.bfloat16)
    attention = _mlir(lambda q: nn.dot_product_attention(q, q, q), (q,), "cuda")
    assert not nn.cudnn_attention_available() and "cudnn" not in attention.lower()
    assert "dot_general" in attention


def test_cli_export_plan_writes_the_program_and_its_description(tmp_path, capsys):
    save_model(tmp_path / "m.safetensors", tiny_model())
    out = tmp_path / "exp"
    assert main(["export", "plan", "--model", str(tmp_path / "m.safetensors"), "--out", str(out), "--lpips-weights", "random",
                 "--num-samples", "4", "--topk", "2", "--iterations", "1", "--len-traj", "2", "--sampler", "ddim2",
                 "--platforms", "cpu,tpu"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    info = json.loads((out / "plan.json").read_text())
    assert printed["platforms"] == info["platforms"] == ["cpu", "tpu"] and info["cuda_attention"] is None
    assert info["cem"]["num_samples"] == 4 and info["sampler"] == "ddim2" and info["inputs"][2]["dtype"] == "uint32"
    exported = X.load(out / "plan.jaxexport")
    ctx = np.zeros(tuple(info["inputs"][0]["shape"]), np.float32)
    res = exported.call(ctx, np.zeros(tuple(info["inputs"][1]["shape"]), np.float32), np.asarray(jax.random.split(jax.random.PRNGKey(0), 1)))
    assert res["deltas"].shape == (1, 2, 3)
    assert main(["export", "plan", "--model", str(tmp_path / "m.safetensors"), "--out", str(out), "--platforms", "gpu"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert Path(out / "plan.jaxexport").is_file()
