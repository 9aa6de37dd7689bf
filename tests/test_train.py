"""The training runner: exact resume, refused checkpoints, data parallelism, both stages end to end."""

import json
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from mwmjax.checkpoints import load_tree, save_tree
from mwmjax.cli import main
from mwmjax.config import override, with_value
from mwmjax.errors import MWMError
from mwmjax.model import load_model
from mwmjax.train import loop
from mwmjax.train.config import load_config

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"


def _losses(run):
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines() if "loss" in line]


def _state(run):
    tree, meta = load_tree(run / "checkpoint.safetensors")
    return tree["state"], meta


@pytest.mark.long
def test_resume_is_bit_for_bit(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    loop.train("stage1", TINY, straight, max_steps=6, progress=False)
    loop.train("stage1", TINY, split, max_steps=3, progress=False)
    loop.train("stage1", TINY, split, max_steps=6, resume=True, progress=False)
    assert len(_losses(straight)) == 6
    assert _losses(split) == _losses(straight)
    (a, meta_a), (b, meta_b) = _state(straight), _state(split)
    assert meta_a["step"] == meta_b["step"] == 6 and meta_a["iterator"] == meta_b["iterator"]
    flat_a, flat_b = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in flat_a] == [p for p, _ in flat_b]
    for (p, x), (_, y) in zip(flat_a, flat_b):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), p
    wm, extra = load_model(straight / "model.safetensors")
    assert extra["stage"] == "stage1" and wm.cfg.hidden_size == 64


def test_sigterm_checkpoints_the_step_and_resume_continues_bit_for_bit(tmp_path, monkeypatch):
    """A preempted job (SIGTERM) finishes its step, writes a checkpoint off the ckpt_every grid and
    stops with an error naming --resume; resuming ends where the uninterrupted run ends."""
    straight, split = tmp_path / "straight", tmp_path / "split"
    loop.train("stage1", TINY, straight, max_steps=6, progress=False)
    write = loop.append_jsonl

    def preempt(path, row):
        write(path, row)
        if row.get("step") == 3:
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(loop, "append_jsonl", preempt)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(MWMError, match=r"stopped by SIGTERM after step 3 of 6.*--resume"):
        loop.train("stage1", TINY, split, max_steps=6, progress=False)
    monkeypatch.setattr(loop, "append_jsonl", write)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is gone with the run
    assert _state(split)[1]["step"] == 3  # ckpt_every is 10: this checkpoint is the stop's
    loop.train("stage1", TINY, split, max_steps=6, resume=True, progress=False)
    assert _losses(split) == _losses(straight)
    a, b = _state(straight)[0], _state(split)[0]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_bad_checkpoints_are_refused(tmp_path):
    run = tmp_path / "run"
    loop.train("stage1", TINY, run, max_steps=2, progress=False)
    cfg = override(load_config(TINY), "train.lr=1.0")
    with pytest.raises(MWMError, match="different config"):
        loop.train("stage1", cfg, run, max_steps=4, resume=True, progress=False)
    with pytest.raises(MWMError, match="stage1"):
        loop.train("acc", override(with_value(load_config(TINY), "init.world_model", str(run / "model.safetensors")),
                              "acc.loss=l2", "acc.steps=2"), run, resume=True, progress=False)
    ck = run / "checkpoint.safetensors"
    good = ck.read_bytes()
    ck.write_bytes(good[: len(good) // 2])
    with pytest.raises(MWMError, match="corrupt"):
        loop.train("stage1", TINY, run, max_steps=4, resume=True, progress=False)
    with pytest.raises(MWMError, match="no checkpoint"):
        loop.train("stage1", TINY, tmp_path / "empty", resume=True, progress=False)


def test_resume_fills_in_config_fields_added_since_the_checkpoint(tmp_path):
    """A checkpoint whose saved config lacks a field (written before the field existed) resumes
    when the run uses that field's default; a saved config this version cannot read is refused."""
    run = tmp_path / "run"
    loop.train("stage1", TINY, run, max_steps=2, progress=False)
    ck = run / "checkpoint.safetensors"
    tree, meta = load_tree(ck)
    del meta["config"]["train"]["fsdp"]  # as a version without the field wrote it
    save_tree(ck, tree, metadata=meta)
    loop.train("stage1", TINY, run, max_steps=3, resume=True, progress=False)
    assert _state(run)[1]["step"] == 3
    with pytest.raises(MWMError, match="different config"):  # a missing field whose default the run does not use
        loop.train("stage1", override(load_config(TINY), "train.fsdp=true"), run, max_steps=4, resume=True, progress=False)
    tree, meta = load_tree(ck)
    meta["config"]["train"]["no_such_field"] = 1
    save_tree(ck, tree, metadata=meta)
    with pytest.raises(MWMError, match="cannot read"):
        loop.train("stage1", TINY, run, max_steps=4, resume=True, progress=False)


@pytest.mark.long
def test_acc_runner_end_to_end_and_resume(tmp_path):
    base = tmp_path / "base"
    loop.train("stage1", TINY, base, max_steps=2, progress=False)
    cfg = with_value(load_config(TINY), "init.world_model", str(base / "model.safetensors"))
    cfg = override(cfg, "data.num_future=3", "data.window=4", "acc.batch_size=2", "acc.steps=4", "acc.loss=l2",
                   "acc.lr=1e-3", "acc.lora.r=4", "acc.lora.alpha=4", "acc.lora.dropout=0.1", "log.every=1",
                   "log.ckpt_every=2", "log.sample_every=4")
    straight, split = tmp_path / "acc", tmp_path / "acc_split"
    out = loop.train("acc", cfg, straight, progress=False)
    assert out["step"] == 4 and np.isfinite(out["last"]["loss"])
    assert (straight / "adapter" / "adapter_model.safetensors").exists() and (straight / "samples" / "step_000004.png").exists()
    loop.train("acc", cfg, split, max_steps=2, progress=False)
    loop.train("acc", cfg, split, resume=True, progress=False)
    assert _losses(split) == _losses(straight)
    merged, extra = load_model(straight / "model.safetensors")
    backbone, _ = load_model(base / "model.safetensors")
    assert extra["stage"] == "acc"
    # the adapters were merged: adaLN weights moved, every other backbone weight is untouched
    ada = lambda wm: np.asarray(wm.params["blocks"]["adaLN_modulation"]["kernel"])
    assert not np.array_equal(ada(merged), ada(backbone))
    np.testing.assert_array_equal(merged.params["blocks"]["mlp"]["fc1"]["kernel"], backbone.params["blocks"]["mlp"]["fc1"]["kernel"])


def test_cli_train(tmp_path, capsys):
    assert main(["train", "stage1", "--config", str(TINY), "--out", str(tmp_path / "r"), "--steps", "2", "--no-progress",
                 "--set", "train.batch_size=2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["step"] == 2 and Path(out["model"]).exists()
    assert main(["train", "acc", "--config", str(TINY), "--out", str(tmp_path / "r2")]) == 2  # stage mismatch
    assert "stage1" in capsys.readouterr().err


SHARDED = r"""
import os, sys, json
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax, numpy as np
from mwmjax.config import override
from mwmjax.train import loop
from mwmjax.train.config import load_config
assert len(jax.devices()) == 4
cfg = load_config(sys.argv[1])
outs = {}
for devices, fsdp in ((1, False), (4, False), (4, True)):
    c = override(cfg, f"train.devices={devices}", f"train.fsdp={fsdp}")
    r = loop.train("stage1", c, sys.argv[2] + f"/d{devices}{fsdp}", max_steps=3, progress=False)
    outs[(devices, fsdp)] = jax.tree_util.tree_leaves(jax.device_get(r["state"]["params"]))
for k in ((4, False), (4, True)):
    for a, b in zip(outs[(1, False)], outs[k]):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-6)
print("ok")
"""


@pytest.mark.long
def test_data_parallel_step_equals_single_device(tmp_path):
    r = subprocess.run([sys.executable, "-c", SHARDED, str(TINY), str(tmp_path)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


@pytest.mark.long
def test_pre_encoded_latents_train_exactly_as_images(tmp_path):
    """data.latents: the dataset is encoded once through the tokenizer and cached; Stage I and
    ACC on the cached latents give the losses of encoding every batch (this pixel tokenizer is
    deterministic; with a VAE, Stage I draws from the posterior and the cache holds its mean; ACC
    checked with its latent loss), the cache is reused while its tag matches and rebuilt when the tokenizer
    changes, and sample grids are drawn from decoded latents."""
    from mwmjax.data.latents import load_latents

    cache = tmp_path / "latents.npz"
    plain, cached = tmp_path / "plain", tmp_path / "cached"
    loop.train("stage1", TINY, plain, max_steps=3, progress=False)
    cfg = override(load_config(TINY), f"data.latents={cache}", "log.sample_every=3")
    loop.train("stage1", cfg, cached, max_steps=3, progress=False)
    np.testing.assert_allclose(_losses(cached), _losses(plain), rtol=1e-5)
    assert (cached / "samples" / "step_000003.png").exists()
    lds, tag = load_latents(cache)
    assert lds.latent_shape == (16, 16, 3) and tag["tokenizer"]["pool"] == 2
    stamp = cache.stat().st_mtime_ns
    loop.train("stage1", cfg, tmp_path / "again", max_steps=1, progress=False)
    assert cache.stat().st_mtime_ns == stamp  # reused
    loop.train("stage1", override(cfg, "tokenizer.scale=0.5"), tmp_path / "other", max_steps=1, progress=False)
    assert cache.stat().st_mtime_ns != stamp and load_latents(cache)[1]["tokenizer"]["scale"] == 0.5

    acc_cfg = override(with_value(load_config(TINY), "init.world_model", str(plain / "model.safetensors")),
                       "data.num_future=3", "data.window=4", "acc.batch_size=2", "acc.steps=2", "acc.loss=l2",
                       "acc.lora.r=4", "log.every=1")
    # (with the LPIPS loss the targets would differ by design: from latents they are the decoded
    # latents, as MWM's code compares, instead of the full-resolution frames)
    loop.train("acc", acc_cfg, tmp_path / "acc_plain", progress=False)
    loop.train("acc", override(acc_cfg, f"data.latents={tmp_path / 'acc_latents.npz'}"), tmp_path / "acc_cached", progress=False)
    np.testing.assert_allclose(_losses(tmp_path / "acc_cached"), _losses(tmp_path / "acc_plain"), rtol=1e-4)


def test_eval_script_reads_a_runs_ema_while_it_trains(tmp_path):
    # experiments/eval_vs_copy.py evaluates a Stage I run folder: the EMA weights of its
    # checkpoint, the same model the run writes as model.safetensors when it stops
    from experiments.eval_vs_copy import world_model

    run = tmp_path / "run"
    loop.train("stage1", TINY, run, max_steps=2, progress=False)
    from_run, what = world_model(run)
    saved, _ = load_model(run / "model.safetensors")
    assert "EMA at step 2" in what and from_run.cfg == saved.cfg and from_run.spec == saved.spec
    for a, b in zip(jax.tree_util.tree_leaves(from_run.params), jax.tree_util.tree_leaves(saved.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    from mwmjax.train import checkpoint

    checkpoint.save(tmp_path / "acc", stage="acc", step=0, state={}, key=jax.random.PRNGKey(0), iterator_state={}, config={})
    with pytest.raises(MWMError, match="Stage I run folder"):
        world_model(tmp_path / "acc")


def test_tree_digest_names_a_parameter_tree_by_its_contents():
    """The latent cache's tag for the tokenizer's weights: equal trees (whatever their containers
    or where they were loaded from) give one digest; one changed value, dtype or name another."""
    import jax.numpy as jnp

    from mwmjax.train.builders import tree_digest

    tree = {"enc": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "dec": [np.ones(2, np.float16)]}
    same = {"dec": [jnp.ones(2, jnp.float16)], "enc": {"w": jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3)}}
    assert tree_digest(tree) == tree_digest(same)
    bumped = {"enc": {"w": tree["enc"]["w"].copy()}, "dec": tree["dec"]}
    bumped["enc"]["w"][1, 2] = np.nextafter(np.float32(5), np.float32(6))
    renamed = {"enc": {"v": tree["enc"]["w"]}, "dec": tree["dec"]}
    retyped = {"enc": {"w": tree["enc"]["w"].astype(np.float64)}, "dec": tree["dec"]}
    assert len({tree_digest(t) for t in (tree, bumped, renamed, retyped)}) == 4
