"""`mwm demo --quick` end to end: the whole pipeline at toy size, report structure, finite numbers."""

import json
from pathlib import Path

import pytest

from mwmjax import shipped
from mwmjax.cli import main
from mwmjax.demo.claims import COPY, MEAN
from mwmjax.demo.run import ABLATIONS, QUICK, check_finite


def _check_quick_report(out: Path, capsys) -> dict:
    """The report, metrics and figures of a `mwm demo --quick --ablations` run in out -> metrics."""
    report = (out / "report.md").read_text()
    res = json.loads((out / "metrics.json").read_text())
    assert res["mode"] == "quick"
    names = list(res["rows"])
    assert names[:2] == [COPY, MEAN] and len(names) == len(QUICK.rows) + 2
    hs = [f"{h}s" for h in QUICK.horizons]
    n = res["settings"]["rollout_samples"]
    for name, row in res["rows"].items():
        assert name in report
        assert sorted(row["lpips"], key=lambda h: float(h[:-1])) == hs and sorted(row["psnr"], key=lambda h: float(h[:-1])) == hs
        assert all(len(row["lpips_values"][h]) == n for h in hs)  # every row on the same n samples
        if name in QUICK.nav_rows:
            for mode in ("open", "closed"):
                m = row[mode]
                assert 0.0 <= m["sr"] <= 1.0 and m["ci"][0] <= m["sr"] <= m["ci"][1]
                assert m["ms_per_plan"] > 0 and m["ne"] >= 0 and len(m["success_values"]) == res["settings"]["nav_episodes"]
        else:
            assert "open" not in row
        if name not in (COPY, MEAN):
            assert row["ate"] >= 0 and row["rpe"] >= 0 and row["ms_per_plan"] > 0
    # the copy row is the same in every model row's own evaluation (the same samples)
    for name in names[2:]:
        copy = res["details"][name]["rollout"]["runs"]["copy last frame"]["horizons"]["1s"]["lpips"]["values"]
        assert copy == res["rows"][COPY]["lpips_values"]["1s"]
    assert check_finite(res["rows"]) == [] and check_finite(res["claims"]) == []
    verdicts = {"holds", "does not hold", "inconclusive"}
    assert {c["verdict"] for c in res["claims"]} <= verdicts and {c["verdict_holm"] for c in res["claims"]} <= verdicts
    for c in res["claims"]:
        assert "ratio" in c or c["test"] == "McNemar exact" or (c["n"] >= 2 and c["ci95"][0] <= c["diff"] <= c["ci95"][1])
    # the few-step claims of both step counts, at every declared horizon
    for k in QUICK.few_steps:
        for h in QUICK.horizons:
            assert any(c["claim"].startswith("the few-step gap") and f"than with {k} at {h} s" in c["claim"]
                       for c in res["claims"])
    assert res["settings"]["horizons"] == [1, 2, 4, 8, 16] and res["settings"]["few_steps"] == [5, 2]
    assert "## The paper's claims, as measured here" in report
    for fig in res["figures"]:
        assert (out / fig).stat().st_size > 0 and fig in report
    assert any("rollout_" in f for f in res["figures"]) and any("nav_map" in f for f in res["figures"])
    assert "report.md" in capsys.readouterr().out
    abl = res["ablations"]
    assert set(abl) == {"Stage I only", *ABLATIONS}
    assert check_finite(abl) == [] and "## Ablations" in report
    k = QUICK.ablation_seeds
    for name, a in abl.items():
        if name != "Stage I only":
            assert a["seeds"] == k and len(a["runs"]) == k
            assert all(a["ci95"][h][0] <= a["lpips"][h] <= a["ci95"][h][1] for h in hs)
    # the variants that restate the base ACC config are one set of runs, trained once in one sweep
    base_runs = abl["ACC loss LPIPS"]["runs"]
    assert abl["context IC state (ICSD)"]["runs"] == base_runs == abl["truncation subset {100..900} (MWM code)"]["runs"]
    assert abl["context IC state (ICSD)"]["lpips"] == abl["ACC loss LPIPS"]["lpips"]
    return res


@pytest.mark.long
def test_demo_quick_end_to_end(tmp_path, capsys, monkeypatch):
    """`mwm demo --quick --ablations`, every part real but the ablations' ACC training: the sweep
    call is recorded and each of its runs gets its own copy of the Stage I model, scaled by a
    factor of its own (the slow test below trains them). So the grid, the seeds, which variants
    share runs and the per-seed intervals are checked in the default suite. Stage I stops at
    step 8 of the quick config's 30 (the slow test runs them all)."""
    import dataclasses

    import jax

    from mwmjax.config import override
    from mwmjax.demo import run as demo_run
    from mwmjax.model import load_model, save_model
    from mwmjax.train import sweep

    calls = []

    def recorded_sweep(stage, base, grid, seeds, out, *, resume=False, progress=True):
        calls.append((stage, base, grid, seeds))
        runs = []
        for i, point in enumerate(grid):
            init = override(base, *(f"{k}={v}" for k, v in point.items())).init.world_model
            wm = load_model(init)[0]
            for s in range(seeds):
                f = 1.0 + 0.1 * (i * seeds + s + 1)
                path = Path(out) / f"p{i}_s{s}.safetensors"
                path.parent.mkdir(parents=True, exist_ok=True)
                save_model(path, wm.replace(params=jax.tree.map(lambda a: a * f, wm.params)))
                runs.append({"name": f"p{i}_s{s}", "model": str(path)})
        return {"runs": runs}

    monkeypatch.setattr(sweep, "run_sweep", recorded_sweep)
    monkeypatch.setattr(demo_run, "QUICK", dataclasses.replace(QUICK, stage1_steps=8))
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--ablations", "--out", str(out), "--no-progress"]) == 0
    _check_quick_report(out, capsys)
    assert json.loads((out / "train" / "stage1" / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 8
    ((stage, base, grid, seeds),) = calls
    abl_dir = out / "ablations"
    assert stage == "acc" and seeds == QUICK.ablation_seeds and base.acc.steps == QUICK.ablation_steps
    assert base.init.world_model == str(abl_dir / "base_stage1.safetensors") and base.acc.loss == "lpips"
    assert grid == [{"acc.loss": "pixel_l2"}, {"acc.loss": "pixel_l1"}, {"acc.loss": "lpips"}, {"acc.context_state": "x0"},
                    {"acc.context_state": "renoised"}, {"acc.subset": "inference"},
                    {"init.world_model": str(abl_dir / "base_scratch.safetensors")}]
    res = json.loads((out / "metrics.json").read_text())["ablations"]
    k = QUICK.ablation_seeds
    assert res["ACC loss LPIPS"]["runs"] == [f"p2_s{s}" for s in range(k)]
    assert res["ACC only (no Stage I)"]["runs"] == [f"p6_s{s}" for s in range(k)]
    lp = [a["lpips"]["1s"] for name, a in res.items() if name not in ("context IC state (ICSD)", "truncation subset {100..900} (MWM code)")]
    assert len(set(lp)) == len(lp)  # every distinct setting scored on its own models


@pytest.mark.slow
def test_demo_quick_end_to_end_with_trained_ablations(tmp_path, capsys):
    """`mwm demo --quick --ablations` with nothing replaced: the ablations' seven ACC settings
    trained as one sweep, one compile each."""
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--ablations", "--out", str(out), "--no-progress"]) == 0
    _check_quick_report(out, capsys)
    sw = json.loads((out / "ablations" / "sweep" / "sweep.json").read_text())
    k = QUICK.ablation_seeds
    assert len(sw["runs"]) == 7 * k and sw["compiles"] == len(sw["groups"]) == 7


def test_check_finite_finds_nan():
    assert check_finite({"a": [1.0, {"b": float("nan")}], "c": 2}) == [".a[1].b"]


def test_retrain_chain_passes_each_stage_the_one_before(tmp_path, monkeypatch):
    """`mwm demo --retrain`'s wiring, the training calls recorded instead of run (the slow test
    below runs them): tokenizer phase 2 starts from phase 1's folder and stops at its vae_steps,
    Stage I encodes with the last phase's tokenizer, ACC starts from Stage I's model, and the
    latent caches move into the run folder."""
    import dataclasses

    from mwmjax.demo import run as demo_run
    from mwmjax.train import loop

    calls = []
    toy = str(shipped.ASSETS / "demo" / "stage1.safetensors")

    def record(kind, cfg, run_dir, *, resume=False, max_steps=None, progress=True):
        calls.append((kind, cfg, Path(run_dir), max_steps))
        return {"model": str(Path(run_dir) / "vae") if kind == "vae" else toy}

    monkeypatch.setattr(loop, "train", record)
    st = dataclasses.replace(demo_run.DemoSettings(), stage1_steps=7, acc_steps=3)
    out = tmp_path / "train"
    m = demo_run.train_models(out, st, progress=False, log=lambda *a: None)
    (k1, v1, d1, n1), (k2, v2, d2, n2), (k3, s1, d3, n3), (k4, ac, d4, n4) = calls
    assert (k1, k2, k3, k4) == ("vae", "vae", "stage1", "acc") and (n1, n2, n3, n4) == (None, 1200, 7, 3)
    assert v1.vae.init is None and v2.vae.init == str(d1 / "vae") and v2.vae.lpips_weight > 0  # world64_vae
    assert s1.tokenizer.vae_path == str(d2 / "vae") and s1.model.hidden_size == 192
    assert s1.data.latents == str(out / "stage1_latents.npz") and ac.data.latents == str(out / "acc_latents.npz")
    assert ac.init.world_model == toy and ac.acc.loss == "lpips"
    assert set(m) == {"Stage I", "MWM", "_runs"} and m["_runs"]["vae1"] == str(d2 / "vae")


@pytest.mark.slow
def test_retrain_trains_the_tokenizer_then_stage1_and_acc_on_it(tmp_path):
    """`mwm demo --retrain`'s chain at toy size: two tokenizer phases (the second continuing from
    the first's folder, stopped at its vae_steps), then Stage I and ACC on that tokenizer, each
    with its own latent cache under the run folder."""
    import dataclasses

    import jax
    import numpy as np
    import yaml

    from mwmjax import checkpoints
    from mwmjax.checkpoints import diffusers
    from mwmjax.demo import run as demo_run

    fx = Path(__file__).parent / "fixtures"
    lp = {"net": "alex", "path": str(fx / "alexnet_features_random.pth"), "lin_path": str(fx / "lpips_alex_lin_v0.1.pth")}
    phase = {"stage": "vae", "seed": 0, "lpips": lp, "log": {"every": 1, "ckpt_every": 100, "sample_every": 0},
             "data": {"source": "sim", "dataset": "sim", "image_size": 32, "num_workers": 0,
                      "sim": {"seed": 0, "num_traj": 8, "traj_len": 80}},
             "vae": {"arch": {"block_out_channels": [8, 8, 8, 8], "layers_per_block": 1, "norm_num_groups": 4},
                     "batch_size": 2, "steps": 2, "crop": 16, "lr": 1e-3, "warmup": 1, "lpips_weight": 0.0,
                     "fit_frames": 8, "eval_frames": 4}}
    paths = []
    for i, v in enumerate([phase["vae"], {**phase["vae"], "crop": None, "steps": 5}]):
        paths.append(tmp_path / f"vae_{i}.yaml")
        paths[-1].write_text(yaml.safe_dump({**phase, "vae": v}))
    lp_set = "lpips={net: alex, path: " + lp["path"] + ", lin_path: " + lp["lin_path"] + "}"
    st = dataclasses.replace(
        demo_run.QUICK, vae_configs=tuple(map(str, paths)), vae_steps=(None, 1),
        overrides=demo_run.QUICK.overrides + (
            "model={input_size: 4, patch_size: 2, in_channels: 4, hidden_size: 32, depth: 1, num_heads: 2, context_size: 4}",
            "tokenizer.vae_path=not-this-one", "tokenizer.kind=vae", "data.latents=not-this-one.npz", "train.steps=3", "acc.steps=1",
            lp_set))
    m = demo_run.train_models(tmp_path / "train", st, progress=False, log=lambda *a: None)
    vae1 = m["_runs"]["vae1"]
    meta = checkpoints.load_tree(Path(vae1).parent / "checkpoint.safetensors")[1]
    assert meta["step"] == 1 and meta["config"]["vae"]["init"] == m["_runs"]["vae0"]  # phase 2 from phase 1
    params, _ = diffusers.load_vae(vae1)
    for name in ("Stage I", "MWM"):  # both models carry the tokenizer this run trained
        ours = jax.tree_util.tree_leaves(m[name].tok_params)
        assert len(ours) == len(jax.tree_util.tree_leaves(params))
        assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(ours, jax.tree_util.tree_leaves(params)))
    assert (tmp_path / "train" / "stage1_latents.npz").exists() and (tmp_path / "train" / "acc_latents.npz").exists()
    assert not Path("not-this-one.npz").exists()
