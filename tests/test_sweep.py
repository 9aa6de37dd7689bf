"""Sweeps: K runs stacked and advanced by one vmapped step are the runs `mwm train` makes; groups
and compilations; exact resume; sharding over a ("runs", "data") mesh; K models evaluated at once.

vmap batches every matmul and reduction of the step over the run axis, which may change the order
XLA sums floats in, so stacked and solo runs are compared with a tolerance (rtol 1e-5 on losses
over a few steps) and never bitwise; a resumed sweep runs the identical program and must be exact.
"""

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
from mwmjax.commands.sweep import parse_grid
from mwmjax.config import override, with_value
from mwmjax.data import ArrayDataset
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.evaluate import RolloutEvalConfig, eval_rollout
from mwmjax.lpips import LPIPSConfig
from mwmjax.model import load_model, stack_models
from mwmjax.sim.synth import synth_arrays
from mwmjax.sim.world import WorldConfig
from mwmjax.stats import t_quantile
from mwmjax.train import loop, sweep
from mwmjax.train.config import load_config

from models import random_lpips, tiny_model

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"
STEPS = 3


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if "loss" in line]


def _leaves(path):
    wm, _ = load_model(path)
    return jax.tree_util.tree_leaves(wm.params)


def _assert_same_run(swept: Path, solo: Path, metrics=("loss", "grad_norm"), rtol=1e-5):
    a, b = _rows(swept), _rows(solo)
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, len(b) + 1))
    for m in metrics:
        np.testing.assert_allclose([r[m] for r in a], [r[m] for r in b], rtol=rtol, err_msg=m)
    # the weights each writes: Adam divides by √v, so a gradient entry that is ~0 can move its
    # weight by a few ulps of lr either way; compare at a tolerance well below lr (3e-4)
    for x, y in zip(_leaves(swept / "model.safetensors"), _leaves(solo / "model.safetensors")):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)


def test_plan_names_overrides_and_seeds():
    base = load_config(TINY)
    runs = sweep.plan(base, {"train.lr": ["3e-4", "1e-3"], "model.hidden_size": [32]}, 2)
    assert [r.seed for r in runs] == [0, 1, 0, 1]
    assert runs[0].overrides == {"train.lr": 3e-4, "model.hidden_size": 32} and runs[3].overrides["train.lr"] == 1e-3
    assert runs[3].cfg.train.lr == 1e-3 and runs[3].cfg.seed == 1 and runs[3].cfg.model.hidden_size == 32
    assert runs[1].name == "train.lr=0.0003_model.hidden_size=32_seed=1"
    with pytest.raises(MWMError, match="unknown config key"):
        sweep.plan(base, {"train.lrr": ["1"]}, 1)
    with pytest.raises(MWMError, match="alike"):
        sweep.plan(base, {"train.lr": ["1e-3", "0.001"]}, 1)
    with pytest.raises(MWMError, match="seed"):
        sweep.plan(base, {}, 0)
    with pytest.raises(MWMError, match="no values"):
        sweep.plan(base, {"train.lr": []}, 1)
    listed = sweep.plan(base, [{"train.lr": "1e-3"}, {"train.lr": 1e-4, "train.ema_decay": 0.5}, {}], 1)
    assert [r.overrides for r in listed] == [{"train.lr": 1e-3}, {"train.lr": 1e-4, "train.ema_decay": 0.5}, {}]
    assert listed[2].name == "seed=0" and listed[1].cfg.train.ema_decay == 0.5 and listed[2].cfg == base
    assert parse_grid(["train.lr=3e-4, 1e-3", "acc.loss=l1,l2"]) == {"train.lr": ["3e-4", "1e-3"], "acc.loss": ["l1", "l2"]}
    for bad in (["train.lr"], ["=1,2"], ["a=1", "a=2"]):
        with pytest.raises(MWMError):
            parse_grid(bad)


def test_groups_split_on_program_settings_only():
    base = load_config(TINY)

    def groups(stage, grid):
        return sweep.group_runs(stage, sweep.plan(base, grid, 2))

    traced = {"train.lr": [1e-3, 3e-4], "train.weight_decay": [0.0, 0.1], "train.ema_decay": [0.9, 0.99],
              "train.clip_norm": [1.0, 10.0]}
    assert groups("stage1", traced) == [list(range(32))]
    assert groups("stage1", {"train.clip_norm": [None, 1.0, 10.0]}) == [[0, 1], [2, 3, 4, 5]]
    assert groups("stage1", {"model.hidden_size": [32, 64]}) == [[0, 1], [2, 3]]
    assert groups("acc", {"acc.lr": [1e-3, 1e-4], "acc.lora.alpha": [4, 8]}) == [list(range(8))]
    assert groups("acc", {"acc.lora.r": [4, 8]}) == [[0, 1], [2, 3]]
    assert groups("acc", {"acc.subset": ["reference", "inference"]}) == [[0, 1], [2, 3]]
    assert groups("acc", {"acc.loss": ["l1", "l2"], "acc.context_state": ["ic", "x0"]}) == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert groups("stage1", {"acc.lr": [1e-3, 1e-4]}) == [[0, 1], [2, 3]]  # traced only for its own stage


def test_seed_table_is_the_t_interval():
    runs = [{"overrides": {"a": 1}, "seed": s, "final": {"loss": v, "step": 3}} for s, v in enumerate((1.0, 2.0, 4.0))]
    runs.append({"overrides": {"a": 2}, "seed": 0, "final": {"loss": 5.0, "step": 3}})
    t1, t2 = sweep.seed_table(runs)
    half = t_quantile(0.95, 2) * np.std([1.0, 2.0, 4.0], ddof=1) / np.sqrt(3)
    assert t1["n"] == 3 and t1["seeds"] == [0, 1, 2] and "step" not in t1["metrics"]
    np.testing.assert_allclose(t1["metrics"]["loss"]["ci95"], [7 / 3 - half, 7 / 3 + half])
    assert abs(half - 4.303 * 1.5275 / np.sqrt(3)) < 1e-3  # t(0.975, 2) = 4.303
    assert t2["n"] == 1 and t2["metrics"]["loss"] == {"mean": 5.0, "ci95": None, "values": [5.0]}


@pytest.mark.long
def test_stage1_sweep_runs_are_the_solo_runs(tmp_path):
    """The issue's "done when" at test size: 2 learning rates × 2 seeds are 4 runs, one compiled
    step, and each ends where `mwm train stage1 --set train.lr=… --set seed=…` ends."""
    cfg = override(load_config(TINY), "log.ckpt_every=2")
    summary = sweep.run_sweep("stage1", cfg, {"train.lr": ["3e-4", "1e-3"]}, 2, tmp_path / "sw", max_steps=STEPS,
                              progress=False)
    assert summary["compiles"] == 1 and len(summary["groups"]) == 1 and len(summary["runs"]) == 4
    written = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert written["compiles"] == 1 and [r["name"] for r in written["runs"]] == [r["name"] for r in summary["runs"]]
    assert [t["n"] for t in written["table"]] == [2, 2] and "± " in (tmp_path / "sw" / "sweep.md").read_text()
    for r in summary["runs"][1:3]:  # one differs from run 0 by its seed, the other by its learning rate
        solo = tmp_path / f"solo_{r['name']}"
        loop.train("stage1", override(cfg, f"train.lr={r['overrides']['train.lr']}", f"seed={r['seed']}"), solo,
                        max_steps=STEPS, progress=False)
        _assert_same_run(tmp_path / "sw" / "runs" / r["name"], solo)
        assert r["final"]["loss"] == _rows(tmp_path / "sw" / "runs" / r["name"])[-1]["loss"]
    losses = [r["final"]["loss"] for r in summary["runs"]]
    assert len(set(losses)) == 4  # every run its own seed / lr
    with pytest.raises(MWMError, match="already holds a sweep"):
        sweep.run_sweep("stage1", cfg, {"train.lr": ["3e-4"]}, 1, tmp_path / "sw", max_steps=1, progress=False)


def test_sweep_resume_is_exact(tmp_path, monkeypatch):
    """A sweep preempted by SIGTERM after step 3 (off the ckpt_every=2 grid) checkpoints that step,
    stops with an error naming --resume, and resumes to the uninterrupted sweep's state bit for bit."""
    cfg = override(load_config(TINY), "log.ckpt_every=2")
    grid = {"train.ema_decay": [0.9, 0.99]}
    sweep.run_sweep("stage1", cfg, grid, 1, tmp_path / "straight", max_steps=4, progress=False)
    write = loop.append_jsonl

    def preempt(path, row):
        write(path, row)
        if row.get("step") == 3 and "ema_decay=0.99" in str(path):  # the group's last run of the step
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(loop, "append_jsonl", preempt)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(MWMError, match=r"stopped by SIGTERM after step 3 of 4.*--resume"):
        sweep.run_sweep("stage1", cfg, grid, 1, tmp_path / "split", max_steps=4, progress=False)
    monkeypatch.setattr(loop, "append_jsonl", write)
    assert signal.getsignal(signal.SIGTERM) is before
    assert load_tree(tmp_path / "split" / "groups" / "0" / "checkpoint.safetensors")[1]["step"] == 3
    second = sweep.run_sweep("stage1", cfg, grid, 1, tmp_path / "split", max_steps=4, resume=True, progress=False)
    assert second["compiles"] <= 1
    untimed = lambda rows: [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]  # noqa: E731
    for name in ("train.ema_decay=0.9_seed=0", "train.ema_decay=0.99_seed=0"):
        straight, split = _rows(tmp_path / "straight" / "runs" / name), _rows(tmp_path / "split" / "runs" / name)
        assert len(straight) == 4 and untimed(split) == untimed(straight)
    a, meta_a = load_tree(tmp_path / "straight" / "groups" / "0" / "checkpoint.safetensors")
    b, meta_b = load_tree(tmp_path / "split" / "groups" / "0" / "checkpoint.safetensors")
    assert meta_a["step"] == meta_b["step"] == 4 and meta_a["iterator"] == meta_b["iterator"]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    with pytest.raises(MWMError, match="different config"):  # another grid is another sweep
        sweep.run_sweep("stage1", cfg, {"train.ema_decay": [0.5, 0.99]}, 1, tmp_path / "split", max_steps=6,
                        resume=True, progress=False)
    # a group checkpoint written before a config field existed resumes when the runs use its default
    ck = tmp_path / "split" / "groups" / "0" / "checkpoint.safetensors"
    tree, meta = load_tree(ck)
    for c in meta["config"]["runs"]:
        del c["train"]["fsdp"]
    save_tree(ck, tree, metadata=meta)
    sweep.run_sweep("stage1", cfg, grid, 1, tmp_path / "split", max_steps=4, resume=True, progress=False)


@pytest.fixture(scope="module")
def base_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("base")
    loop.train("stage1", TINY, d, max_steps=2, progress=False)
    return d / "model.safetensors"


def _acc_cfg(base_model):
    return override(with_value(load_config(TINY), "init.world_model", str(base_model)), "data.num_future=3",
                    "data.window=4", "acc.batch_size=2", "acc.steps=3", "acc.loss=l2", "acc.lr=1e-3", "acc.lora.r=4",
                    "acc.lora.dropout=0.1", "log.every=1", "log.ckpt_every=3")


def test_acc_sweep_runs_are_the_solo_runs(tmp_path, base_model):
    """ACC: a LoRA α (the traced α/r scale) × 2 seeds grid, one compiled step; each run equals its
    `mwm train acc` run (latent loss, so no LPIPS weights are needed; dropout on)."""
    cfg = _acc_cfg(base_model)
    s = sweep.run_sweep("acc", cfg, {"acc.lora.alpha": [4, 8]}, 2, tmp_path / "sw", progress=False)
    assert s["compiles"] == 1 and len(s["runs"]) == 4
    for r in (s["runs"][1], s["runs"][2]):
        solo = tmp_path / f"solo_{r['name']}"
        loop.train("acc", override(cfg, f"acc.lora.alpha={r['overrides']['acc.lora.alpha']}", f"seed={r['seed']}"), solo,
                     progress=False)
        _assert_same_run(tmp_path / "sw" / "runs" / r["name"], solo, metrics=("loss", "latent_mse", "k", "grad_norm"))
        assert (tmp_path / "sw" / "runs" / r["name"] / "adapter" / "adapter_config.json").exists()
        peft = json.loads((tmp_path / "sw" / "runs" / r["name"] / "adapter" / "adapter_config.json").read_text())
        assert peft["lora_alpha"] == r["overrides"]["acc.lora.alpha"]


@pytest.mark.long
def test_cli_sweep_with_two_groups(tmp_path, capsys):
    """Clipping on or off is a program choice: two groups, two compilations."""
    assert main(["sweep", "stage1", "--config", str(TINY), "--grid", "train.clip_norm=null,1.0", "--seeds", "1", "--out",
                 str(tmp_path / "d"), "--steps", "1", "--set", "train.batch_size=2", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out == {"runs": 2, "groups": 2, "compiles": 2, "diverged": [], "sweep": f"{tmp_path / 'd'}/sweep.json"}
    s = json.loads((tmp_path / "d" / "sweep.json").read_text())
    assert [r["group"] for r in s["runs"]] == [0, 1] and [r["overrides"] for r in s["runs"]] == [
        {"train.clip_norm": None}, {"train.clip_norm": 1.0}]
    assert main(["sweep", "acc", "--config", str(TINY), "--out", str(tmp_path / "e")]) == 2
    assert "mwm sweep stage1" in capsys.readouterr().err


SHARDED = r"""
import os, sys, json
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax, numpy as np
from pathlib import Path
from mwmjax.config import override
from mwmjax.train import sweep
from mwmjax.train.config import load_config
assert len(jax.devices()) == 4
cfg = override(load_config(sys.argv[1]), "log.every=1")
out = Path(sys.argv[2])
def losses(d, s):
    return {r["name"]: [json.loads(l)["loss"] for l in (d / "runs" / r["name"] / "metrics.jsonl").read_text().splitlines()]
            for r in s["runs"]}
# 2 runs of batch 4 on 4 devices: a 2 x 2 mesh, so both axes (runs and data) are split
grid = {"train.lr": ["1e-3"]}
ref = sweep.run_sweep("stage1", cfg, grid, 2, out / "ref", max_steps=3, devices=1, progress=False)
sh = sweep.run_sweep("stage1", cfg, grid, 2, out / "sh", max_steps=3, devices=4, progress=False)
a, b = losses(out / "ref", ref), losses(out / "sh", sh)
assert a.keys() == b.keys()
for k in a:
    np.testing.assert_allclose(a[k], b[k], rtol=2e-5)
assert sh["compiles"] == 1
from mwmjax.train import parallel
assert dict(parallel.runs_mesh(4, 4, 4).shape) == {"runs": 4, "data": 1}
assert dict(parallel.runs_mesh(4, 2, 4).shape) == {"runs": 2, "data": 2}
assert dict(parallel.runs_mesh(4, 3, 2).shape) == {"runs": 1, "data": 2}
assert parallel.runs_mesh(4, 3, 3) is None
print("ok")
"""


@pytest.mark.long
def test_sweep_sharded_over_runs_and_data(tmp_path):
    r = subprocess.run([sys.executable, "-c", SHARDED, str(TINY), str(tmp_path)], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


def test_eval_rollout_of_k_models_equals_separate_evaluations():
    """K models through the rollout evaluation in one vmapped call score as K separate
    `eval_rollout` calls: per-sample values of every run, mode and horizon."""
    frames, poses = synth_arrays(0, 3, 24, image_size=32, world_config=WorldConfig(size=12))
    ds = ArrayDataset(frames, poses)
    cfg = RolloutEvalConfig(samplers=(SamplerConfig("ddim", 2),), modes=("rollout", "time"), rollout_fps=(1,), horizons_s=(1, 2),
                            num_future=8, batch_size=2, max_samples=3, mean_frames=8)
    wms = [tiny_model(seed) for seed in (0, 1, 2)]
    lp = (random_lpips(0), LPIPSConfig())
    together = eval_rollout(wms, ds, cfg, lpips=lp, log=lambda *_: None)
    assert len(together) == 3
    for wm, res in zip(wms, together):
        alone = eval_rollout(wm, ds, cfg, lpips=lp, log=lambda *_: None)
        assert res["runs"].keys() == alone["runs"].keys()
        for run, r in alone["runs"].items():
            for h, e in r["horizons"].items():
                for m in ("lpips", "psnr", "ssim"):
                    np.testing.assert_allclose(res["runs"][run]["horizons"][h][m]["values"], e[m]["values"], rtol=1e-4,
                                               atol=1e-5, err_msg=f"{run} {h} {m}")
    # the models differ, so the comparison above is not between equal numbers
    lp0 = together[0]["runs"]["DDIM 2 rollout 1fps"]["horizons"]["2s"]["lpips"]["values"]
    lp1 = together[1]["runs"]["DDIM 2 rollout 1fps"]["horizons"]["2s"]["lpips"]["values"]
    assert not np.allclose(lp0, lp1)
    with pytest.raises(MWMError, match="architecture"):
        stack_models([wms[0], tiny_model(0, input_size=4)])


def test_markdown_of_a_settings_list_with_different_keys():
    """A list of named settings need not set the same keys (the demo's ablations): the table has a
    column per key any setting names, "(base)" where a setting leaves the base value."""
    from mwmjax.train.sweep import sweep_markdown

    m = lambda v: {"loss": {"mean": v, "ci95": None, "values": [v]}}  # noqa: E731
    table = [{"overrides": {}, "n": 1, "seeds": [0], "metrics": m(0.5)},
             {"overrides": {"acc.loss": "l2"}, "n": 1, "seeds": [0], "metrics": m(0.25)},
             {"overrides": {"acc.context_state": "x0"}, "n": 1, "seeds": [0], "metrics": m(0.125)}]
    md = sweep_markdown({"stage": "acc", "runs": [{}] * 3, "groups": [{}] * 3, "compiles": 3, "table": table})
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert lines[0].replace(" ", "") == "|acc.loss|acc.context_state|seeds|loss|"
    assert [c.strip() for c in lines[2].strip("|").split("|")] == ["(base)", "(base)", "1", "0.5"]
    assert [c.strip() for c in lines[3].strip("|").split("|")] == ["l2", "(base)", "1", "0.25"]
    assert [c.strip() for c in lines[4].strip("|").split("|")] == ["(base)", "x0", "1", "0.125"]
