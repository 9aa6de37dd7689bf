"""The non-finite guard: a step that is not finite is never applied; "stop" ends a run with a
clear error and leaves what it had written, "skip" drops the update and goes on; a sweep freezes
only the diverged run; every metrics file is strict JSON."""

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import cdit, optim, vae
from mwmjax.checkpoints import load_tree
from mwmjax.cli import main
from mwmjax.config import override
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSConfig, init_lpips
from mwmjax.model import load_model
from mwmjax.tokenizer import pixel_tokenizer
from mwmjax.train import acc, guard, loop, stage1, sweep
from mwmjax.train import vae as TV
from mwmjax.train.config import load_config

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"
DIVERGE = ["--set", "train.lr=1e6", "--set", "train.clip_norm=1e12"]  # the case: finite at step 1, not after


def _refuse_constant(name):
    raise ValueError(f"non-standard JSON literal {name}")


def strict_lines(path: Path) -> list[dict]:
    """Every line of a JSON-lines file, parsed by a parser that refuses NaN and Infinity."""
    return [json.loads(line, parse_constant=_refuse_constant) for line in path.read_text().splitlines() if line.strip()]


def strict_file(path: Path):
    return json.loads(path.read_text(), parse_constant=_refuse_constant)


# ------------------------------------------------------------------------- the pure guard
def _record(state):
    return {k: int(v) for k, v in state["guard"].items()}


@pytest.mark.parametrize("mode", guard.MODES)
def test_guard_applies_finite_steps_and_drops_the_others(mode):
    """Finite steps take the new state; a step with a NaN loss, an Inf gradient norm or a NaN
    parameter keeps the old one; "stop" then keeps it for every later step, "skip" does not."""
    s0 = {"params": {"w": jnp.zeros(3)}, "opt": jnp.zeros(()), "guard": guard.init()}
    ok = lambda s, v: guard.apply(s, {"params": {"w": s["params"]["w"] + v}, "opt": s["opt"] + 1},
                                  jnp.float32(v), jnp.float32(1.0), {"w": s["params"]["w"] + v}, mode)
    s1 = ok(s0, 1.0)
    np.testing.assert_array_equal(s1["params"]["w"], [1, 1, 1])
    assert _record(s1) == {"steps": 1, "skipped": 0, "first": -1, "what": 0}
    bad_new = {"params": {"w": jnp.array([2.0, jnp.nan, 2.0])}, "opt": s1["opt"] + 1}
    s2 = guard.apply(s1, bad_new, jnp.float32(jnp.nan), jnp.float32(jnp.inf), bad_new["params"], mode)
    np.testing.assert_array_equal(s2["params"]["w"], [1, 1, 1])  # the state before the step, leaf for leaf
    assert float(s2["opt"]) == 1.0
    assert _record(s2) == {"steps": 2, "skipped": 1, "first": 2, "what": 7}
    s3 = ok(s2, 1.0)  # a finite step after the bad one
    if mode == "stop":
        np.testing.assert_array_equal(s3["params"]["w"], [1, 1, 1])
        assert _record(s3) == {"steps": 3, "skipped": 2, "first": 2, "what": 7}
    else:
        np.testing.assert_array_equal(s3["params"]["w"], [2, 2, 2])
        assert _record(s3) == {"steps": 3, "skipped": 1, "first": 2, "what": 7}


@pytest.mark.parametrize("loss,grad,param,what", [(np.nan, 1.0, 0.0, 1), (1.0, np.inf, 0.0, 2), (1.0, 1.0, -np.inf, 4),
                                                  (np.inf, np.nan, 0.0, 3)])
def test_guard_names_each_quantity(loss, grad, param, what):
    s = {"p": jnp.zeros(2), "guard": guard.init()}
    new = {"p": jnp.array([0.0, param])}
    out = guard.apply(s, new, jnp.float32(loss), jnp.float32(grad), new, "stop")
    assert _record(out)["what"] == what and _record(out)["first"] == 1
    assert guard.describe(what) == {1: "loss", 2: "gradient norm", 4: "updated parameters",
                                    3: "loss and gradient norm"}[what]
    assert guard.describe(7) == "loss, gradient norm and updated parameters"


def test_guard_record_stays_int32_scalars_and_empty_trees_are_finite():
    """The record is int32 () arrays before and after any step (a float one would change the state's
    dtypes between steps: a second compilation, and donated buffers that do not fit)."""
    g0 = guard.init()
    s = {"p": jnp.zeros(2), "guard": g0}
    bad = {"p": jnp.full(2, jnp.nan)}
    for mode in guard.MODES:
        for out in (guard.apply(s, bad, jnp.float32(jnp.nan), jnp.float32(jnp.inf), bad, mode),
                    guard.apply(s, {"p": jnp.ones(2)}, jnp.float32(1.0), jnp.float32(1.0), {"p": jnp.ones(2)}, mode)):
            for rec in (g0, out["guard"]):
                assert sorted(rec) == ["first", "skipped", "steps", "what"]
                assert all(v.shape == () and v.dtype == jnp.int32 for v in rec.values()), rec
    empty = guard.all_finite({})
    assert empty.shape == () and empty.dtype == jnp.bool_ and bool(empty)
    assert guard.describe(0) == "nothing"


def test_guard_starts_a_record_for_a_state_saved_without_one():
    """A checkpoint written before the guard existed resumes: its first step starts the record."""
    new = {"p": jnp.ones(2)}
    out = guard.apply({"p": jnp.zeros(2)}, new, jnp.float32(1.0), jnp.float32(1.0), new, "stop")
    assert _record(out) == {"steps": 1, "skipped": 0, "first": -1, "what": 0}


def test_every_trainer_refuses_an_unknown_mode_naming_its_config_section():
    for section, make in (("train", lambda: stage1.Stage1Config(on_nonfinite="ignore")),
                          ("acc", lambda: acc.ACCConfig(on_nonfinite="ignore")),
                          ("vae", lambda: TV.VAETrainConfig(on_nonfinite="ignore"))):
        with pytest.raises(ValueError, match=rf"^{section}\.on_nonfinite must be one of"):
            make()


# ------------------------------------------------------------- each stage's compiled step
def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_stage1_step_keeps_the_state_on_a_nan_batch():
    mcfg = cdit.CDiTConfig(input_size=8, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=2)
    tok_params, tok_cfg = None, pixel_tokenizer()
    setup = stage1.Stage1Setup(mcfg, tok_cfg, stage1.Stage1Config(batch_size=2, lr=1e-3))
    step = stage1.make_train_step(setup, donate=False)
    state = stage1.init_state(cdit.init(jax.random.PRNGKey(0), mcfg))
    rng = np.random.default_rng(0)
    batch = {"obs": rng.uniform(-1, 1, (2, 2, 8, 8, 3)).astype(np.float32),
             "goals": rng.uniform(-1, 1, (2, 1, 8, 8, 3)).astype(np.float32),
             "actions": rng.normal(size=(2, 1, 3)).astype(np.float32), "rel_t": np.full((2, 1), 1 / 128, np.float32)}
    assert _record(state) == {"steps": 0, "skipped": 0, "first": -1, "what": 0}  # the record from the start
    good, _ = step(state, batch, jax.random.PRNGKey(1), tok_params)
    # the same tree out as in: the compiled step's second call reuses its program
    assert jax.tree_util.tree_structure(good) == jax.tree_util.tree_structure(state)
    assert not _leaves_equal(good["params"], state["params"]) and _record(good)["first"] == -1
    poisoned = dict(batch, goals=np.full_like(batch["goals"], np.nan))
    kept, m = step(good, poisoned, jax.random.PRNGKey(2), tok_params)
    assert not np.isfinite(float(m["loss"]))
    trained = ("params", "ema", "opt")
    assert _leaves_equal({k: kept[k] for k in trained}, {k: good[k] for k in trained})
    assert _record(kept) == {"steps": 2, "skipped": 1, "first": 2, "what": 7}
    # "stop" (the config's default) keeps the state for every later step, finite or not
    after, _ = step(kept, batch, jax.random.PRNGKey(3), tok_params)
    assert _leaves_equal({k: after[k] for k in trained}, {k: good[k] for k in trained})
    assert _record(after) == {"steps": 3, "skipped": 2, "first": 2, "what": 7}


def test_acc_step_keeps_the_adapters_on_a_nan_batch():
    mcfg = cdit.CDiTConfig(input_size=8, in_channels=3, hidden_size=32, depth=1, num_heads=2, context_size=2)
    params = cdit.init(jax.random.PRNGKey(0), mcfg)
    params = jax.tree_util.tree_map_with_path(  # nonzero adaLN / final layers, so the adapters get gradients
        lambda p, a: 0.02 * jax.random.normal(jax.random.PRNGKey(len(p)), a.shape) if "adaLN" in str(p) or "final" in str(p) else a,
        params)
    tok_params, tok_cfg = None, pixel_tokenizer()
    a = acc.ACCConfig(loss="l2", lr=1e-3)
    setup = acc.ACCSetup(mcfg, tok_cfg, a, LPIPSConfig("alex"))
    step = acc.make_acc_step(setup, donate=False)
    frozen = acc.Frozen(params, tok_params, None)
    state = acc.init_state(jax.random.PRNGKey(1), params, a)
    rng = np.random.default_rng(0)
    batch = {"obs": rng.uniform(-1, 1, (2, 2, 8, 8, 3)).astype(np.float32),
             "targets": rng.uniform(-1, 1, (2, 2, 8, 8, 3)).astype(np.float32),
             "actions": (0.3 * rng.normal(size=(2, 2, 3))).astype(np.float32), "rel_t": np.full((2, 2), 1 / 128, np.float32)}
    good, _ = step(state, batch, jax.random.PRNGKey(2), frozen)
    assert not _leaves_equal(good["lora"], state["lora"])
    kept, m = step(good, dict(batch, targets=np.full_like(batch["targets"], np.nan)), jax.random.PRNGKey(3), frozen)
    assert not np.isfinite(float(m["loss"]))
    assert _leaves_equal(kept["lora"], good["lora"]) and _leaves_equal(kept["opt"], good["opt"])
    assert _record(kept)["first"] == 2


def test_vae_step_keeps_the_state_on_a_nan_batch():
    arch = vae.VAEConfig(block_out_channels=(8, 8), layers_per_block=1, norm_num_groups=4, scaling_factor=1.0)
    lc = LPIPSConfig("alex")
    step = TV.make_train_step(arch, TV.VAETrainConfig(lr=1e-3, warmup=0, steps=4, lpips_weight=0.0), lc, donate=False)
    state = TV.init_state(vae.init_vae(jax.random.PRNGKey(0), arch))
    x = np.random.default_rng(0).uniform(-1, 1, (2, 16, 16, 3)).astype(np.float32)
    lp = init_lpips(jax.random.PRNGKey(3), lc)
    good, _ = step(state, x, jax.random.PRNGKey(1), lp)
    kept, m = step(good, np.full_like(x, np.nan), jax.random.PRNGKey(2), lp)
    assert not np.isfinite(float(m["loss"]))
    assert _leaves_equal(kept["params"], good["params"]) and isinstance(kept["opt"], optim.AdamWState)
    assert _leaves_equal(kept["opt"], good["opt"]) and _record(kept)["first"] == 2


# ----------------------------------------------------------------------- runs and sweeps
def test_a_diverging_run_stops_with_a_clear_error_and_keeps_what_it_wrote(tmp_path, capsys):
    """The issue's case (lr 1e6, no effective clipping): exit code 2, a message naming the step,
    the quantity and the fix; the checkpoint of the last finite step is kept and no model is
    written; every line of metrics.jsonl is strict JSON. A fresh run into the folder of an earlier
    run is refused before it starts, so the earlier run's files stay as they were."""
    earlier = tmp_path / "earlier"
    assert main(["train", "stage1", "--config", str(TINY), "--out", str(earlier), "--steps", "2", "--no-progress"]) == 0
    before = {f.name: f.read_bytes() for f in earlier.iterdir() if f.is_file()}
    capsys.readouterr()
    rc = main(["train", "stage1", "--config", str(TINY), "--out", str(earlier), "--steps", "6", "--no-progress", *DIVERGE])
    assert rc == 2 and "--resume" in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in earlier.iterdir() if f.is_file()} == before

    run = tmp_path / "run"
    rc = main(["train", "stage1", "--config", str(TINY), "--out", str(run), "--steps", "6", "--no-progress",
               *DIVERGE, "--set", "log.ckpt_every=1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "non-finite (NaN or Inf) at step 2" in err and "train.lr" in err and "--on-nonfinite skip" in err
    assert "checkpoint" in err and "(step 1)" in err
    assert not (run / "model.safetensors").exists()  # a diverged run writes no model
    tree, meta = load_tree(run / "checkpoint.safetensors")  # step 1 was saved and is finite
    assert meta["step"] == 1 and all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(tree["state"]))
    rows = strict_lines(run / "metrics.jsonl")
    assert [r["step"] for r in rows if "loss" in r] == [1]  # step 1 only: step 2 diverged


def test_skip_drops_non_finite_updates_counts_them_and_finishes(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "stage1", "--config", str(TINY), "--out", str(run), "--steps", "4", "--no-progress",
                 *DIVERGE, "--on-nonfinite", "skip"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1], parse_constant=_refuse_constant)
    rows = [r for r in strict_lines(run / "metrics.jsonl") if "loss" in r]
    assert [r["skipped"] for r in rows] == [0, 1, 2, 3]  # step 1 is finite, every later one is not
    assert rows[-1]["loss"] is None and printed["loss"] is None  # a non-finite number is written as null
    wm, extra = load_model(run / "model.safetensors")
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(wm.params))
    assert extra["config"]["train"]["on_nonfinite"] == "skip"


def test_a_sweep_freezes_the_diverged_run_and_the_others_go_on(tmp_path):
    base = override(load_config(TINY), "train.clip_norm=1e12")
    out = tmp_path / "sw"
    summary = sweep.run_sweep("stage1", base, {"train.lr": ["3e-4", "1e6"]}, 1, out, max_steps=4, progress=False)
    assert len(summary["groups"]) == 1  # both runs in one compiled step
    by_lr = {r["overrides"]["train.lr"]: r for r in summary["runs"]}
    good, bad = by_lr[3e-4], by_lr[1e6]
    assert "diverged" not in good and good["final"]["step"] == 4 and Path(good["model"]).exists()
    assert bad["diverged"] == {"step": 2, "what": bad["diverged"]["what"]} and bad["model"] is None
    assert not (out / "runs" / bad["name"] / "model.safetensors").exists()
    assert bad["final"]["step"] == 1  # its last finite row
    rows = strict_lines(out / "runs" / bad["name"] / "metrics.jsonl")
    assert [r["step"] for r in rows if "loss" in r] == [1] and rows[-1]["diverged"]["step"] == 2
    assert len([r for r in strict_lines(out / "runs" / good["name"] / "metrics.jsonl") if "loss" in r]) == 4
    table = {t["overrides"]["train.lr"]: t for t in strict_file(out / "sweep.json")["table"]}
    assert table[1e6]["n"] == 0 and table[1e6]["diverged"] == [0] and table[1e6]["metrics"] == {}
    assert table[3e-4]["n"] == 1 and table[3e-4]["diverged"] == []
    assert "diverged" in (out / "sweep.md").read_text()
    # the stacked run equals the same run alone (the diverged neighbour changed nothing)
    solo = loop.train("stage1", override(base, "train.lr=3e-4"), tmp_path / "solo", max_steps=4, progress=False)
    assert math.isclose(good["final"]["loss"], solo["last"]["loss"], rel_tol=1e-5)


def test_metrics_lines_are_strict_json(tmp_path):
    path = tmp_path / "m.jsonl"
    loop.append_jsonl(path, {"step": 1, "loss": float("nan"), "grad_norm": np.float32(np.inf), "eval": {"x": [1.0, -np.inf]}})
    assert strict_lines(path) == [{"step": 1, "loss": None, "grad_norm": None, "eval": {"x": [1.0, None]}}]


def test_cli_on_nonfinite_sets_the_stages_section():
    from mwmjax.commands.train import flag_settings

    class A:
        on_nonfinite, stage, log = "skip", "acc", []
    assert flag_settings(A) == ["acc.on_nonfinite=skip"]
    A.on_nonfinite, A.stage = None, "vae"
    assert flag_settings(A) == []
    A.on_nonfinite = "stop"
    assert flag_settings(A) == ["vae.on_nonfinite=stop"]
    with pytest.raises(MWMError):
        override(load_config(TINY), "train.on_nonfinite=ignore")
