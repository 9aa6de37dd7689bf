"""`mwm demo --quick` end to end: the whole pipeline at toy size, report structure, finite numbers."""

import json
from pathlib import Path

import pytest

from mwmjax import shipped
from mwmjax.cli import main
from mwmjax.demo.claims import COPY, MEAN
from mwmjax.demo.run import ABLATIONS, PARADIGMS, QUICK, SECOND_WORLD, check_finite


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
    pa = res["paradigm"]
    assert pa["world_seed"] == SECOND_WORLD and pa["updates"] == QUICK.ablation_steps and list(pa["rows"]) == list(PARADIGMS)
    assert check_finite(pa) == [] and "## Training paradigm on a second world" in report
    for name, a in pa["rows"].items():
        assert a["train_s"] >= 0 and (name == "no adaptation" or (a["seeds"] == k and len(a["runs"]) == k))
        assert a["ci95"] is None if name == "no adaptation" else all(a["ci95"][h][0] <= a["lpips"][h] <= a["ci95"][h][1] for h in hs)
    assert res["ablation_seconds"] > 0 and "The ablations took" in report
    # the variants that restate the base ACC config are one set of runs, trained once in one sweep
    base_runs = abl["ACC loss LPIPS"]["runs"]
    assert abl["context IC state (ICSD)"]["runs"] == base_runs == abl["truncation subset {100..900} (MWM code)"]["runs"]
    assert abl["context IC state (ICSD)"]["lpips"] == abl["ACC loss LPIPS"]["lpips"]
    return res


@pytest.mark.long
def test_demo_quick_end_to_end(tmp_path, capsys, monkeypatch):
    """`mwm demo --quick --ablations`, every part real but the ablations' training: the sweep
    calls are recorded and each of their runs gets its own copy of its initial model, scaled by a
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
                f = 1.0 + 0.1 * (i * seeds + s + 1) + 0.01 * len(calls)  # a factor of every run's own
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
    (stage, base, grid, seeds), *paradigm = calls
    abl_dir = out / "ablations"
    k, t = QUICK.ablation_seeds, QUICK.ablation_steps
    assert stage == "acc" and seeds == k and base.acc.steps == t
    assert base.init.world_model == str(abl_dir / "base_stage1.safetensors") and base.acc.loss == "lpips"
    assert grid == [{"acc.loss": "pixel_l2"}, {"acc.loss": "pixel_l1"}, {"acc.loss": "lpips"}, {"acc.context_state": "x0"},
                    {"acc.context_state": "renoised"}, {"acc.subset": "inference"}]
    res = json.loads((out / "metrics.json").read_text())
    abl = res["ablations"]
    assert abl["ACC loss LPIPS"]["runs"] == [f"p2_s{s}" for s in range(k)]
    lp = [a["lpips"]["1s"] for name, a in abl.items() if name not in ("context IC state (ICSD)", "truncation subset {100..900} (MWM code)")]
    assert len(set(lp)) == len(lp)  # every distinct setting scored on its own models
    # ablation (iii): every variant from the trained Stage I, on the second world, at t updates in all
    base_file = str(abl_dir / "base_stage1.safetensors")  # the same file as the ablations' base
    (_, ft, ft_grid, ft_seeds), (_, ac, ac_grid, ac_seeds), (_, half, _, _), (_, both, both_grid, both_seeds) = paradigm
    assert [c[0] for c in paradigm] == ["stage1", "acc", "stage1", "acc"]
    assert ft.init.world_model == ac.init.world_model == half.init.world_model == base_file
    assert ft.train.steps == t and ac.acc.steps == t and half.train.steps + both.acc.steps == t
    assert ft_grid == ac_grid == [{}] and ft_seeds == ac_seeds == k and both_seeds == 1
    assert [g["init.world_model"] for g in both_grid] == [str(abl_dir / "paradigm" / "fine-tune_half" / f"p0_s{s}.safetensors")
                                                         for s in range(k)]
    assert all(c.data.sim.world == SECOND_WORLD for c in (ft, ac, half, both))
    pa = res["paradigm"]["rows"]
    assert len({a["lpips"]["1s"] for a in pa.values()}) == len(PARADIGMS)
    # a rerun into the same folder reuses every row evaluated with the same settings and weights
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert again["evaluated"] == res["evaluated"] and again["rows"] == res["rows"] and again["claims"] == res["claims"]
    assert "Rows reused from an earlier run" in (out / "report.md").read_text() and again["ablations"] is None


@pytest.mark.slow
def test_demo_quick_end_to_end_with_trained_ablations(tmp_path, capsys):
    """`mwm demo --quick --ablations` with nothing replaced: the ablations' six ACC settings
    trained as one sweep, one compile each, and ablation (iii)'s Stage I and ACC runs."""
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--ablations", "--out", str(out), "--no-progress"]) == 0
    _check_quick_report(out, capsys)
    sw = json.loads((out / "ablations" / "sweep" / "sweep.json").read_text())
    k = QUICK.ablation_seeds
    assert len(sw["runs"]) == 6 * k and sw["compiles"] == len(sw["groups"]) == 6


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
    st = dataclasses.replace(demo_run.DemoSettings(), stage1_steps=7, acc_steps=3, few_steps=(5, 2))
    out = tmp_path / "train"
    m = demo_run.train_models(out, st, progress=False, log=lambda *a: None)
    (k1, v1, d1, n1), (k2, v2, d2, n2), (k3, s1, d3, n3), (k4, ac, d4, n4), (k5, ac2, d5, n5) = calls
    assert (k1, k2, k3, k4, k5) == ("vae", "vae", "stage1", "acc", "acc") and (n1, n2, n3, n4, n5) == (None, 1200, 7, 3, 3)
    # ACC per step count: the paper's subset for 5 steps, the sampler's own steps for 2
    assert (ac.acc.train_steps, ac.acc.subset, ac2.acc.train_steps, ac2.acc.subset) == (5, "reference", 2, "inference")
    assert ac2.init.world_model == toy and d5 == out / "acc_k2" and ac2.data.latents == str(out / "acc_k2_latents.npz")
    assert v1.vae.init is None and v2.vae.init == str(d1 / "vae") and v2.vae.lpips_weight > 0  # world64_vae
    assert s1.tokenizer.vae_path == str(d2 / "vae") and s1.model.hidden_size == 192
    assert s1.data.latents == str(out / "stage1_latents.npz") and ac.data.latents == str(out / "acc_latents.npz")
    assert ac.init.world_model == toy and ac.acc.loss == "lpips"
    assert set(m) == {"Stage I", "MWM", "MWM · 2 steps", "_runs"} and m["_runs"]["vae1"] == str(d2 / "vae")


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


def _paradigm_configs(tmp_path, base_file):
    from mwmjax.config import override
    from mwmjax.demo.run import paradigm_configs
    from mwmjax.model import load_model
    from mwmjax.train.config import load_config

    small = ("data.sim={seed: 0, num_traj: 4, traj_len: 40}", "data.num_workers=0")
    s1, ac = (override(load_config(name), *small) for name in ("demo_stage1", "demo_acc"))
    base = load_model(base_file)[0]
    return base, paradigm_configs(base, Path(base_file), s1, ac, 4, tmp_path)


def test_paradigm_acc_only_starts_from_the_pretrained_model_so_its_lora_learns(tmp_path):
    """Ablation (iii)'s ACC-only variant starts from the Stage I model, not a fresh CDiT (whose
    zero final layer gives every LoRA gradient exactly 0): one update moves LoRA's B off its zero
    init, which Adam does only for a nonzero gradient. The same update from a fresh CDiT leaves
    B at 0 (the old, degenerate variant). The L2 loss keeps the test free of LPIPS weights."""
    import jax
    import numpy as np

    from mwmjax import cdit
    from mwmjax.checkpoints import peft
    from mwmjax.config import override
    from mwmjax.model import save_model
    from mwmjax.train import loop

    base_file = Path(shipped.ASSETS) / "demo" / "stage1.safetensors"
    base, cfgs = _paradigm_configs(tmp_path, base_file)
    assert cfgs["acc"].init.world_model == str(base_file) and (cfgs["acc"].acc.steps, cfgs["acc half"].acc.steps) == (4, 2)
    assert (cfgs["fine-tune"].train.steps, cfgs["fine-tune half"].train.steps) == (4, 2)
    assert all((c.data.sim.world, c.data.sim.seed) == (SECOND_WORLD, SECOND_WORLD) for c in cfgs.values())
    assert cfgs["fine-tune"].init.world_model == str(base_file) and cfgs["fine-tune"].train.ema_warmup
    assert cfgs["fine-tune"].tokenizer == base.tok_cfg  # the pixel tokenizer, as the model records it
    scratch = tmp_path / "scratch.safetensors"
    save_model(scratch, base.replace(params=cdit.init(jax.random.PRNGKey(0), base.cfg)))

    def lora_b_after_one_update(init: Path, name: str) -> float:
        cfg = override(cfgs["acc"], f"init.world_model={init}", "acc.loss=l2", "acc.batch_size=1", "acc.lora.dropout=0.0",
                       "log={every: 1, sample_every: 0, ckpt_every: 1000}")
        loop.train("acc", cfg, tmp_path / name, max_steps=1, progress=False)
        adapters, _ = peft.load_peft(tmp_path / name / "adapter", base.params)
        return max(float(np.abs(np.asarray(a["B"])).max()) for a in adapters.values())

    assert lora_b_after_one_update(base_file, "acc_only") > 0
    assert lora_b_after_one_update(scratch, "from_scratch") == 0.0


def test_paradigm_fine_tuning_reads_the_models_own_vae(tmp_path):
    """A VAE embedded in the model file is written out as a diffusers folder, and Stage I's
    tokenizer section names it: fine-tuning encodes with exactly the model's tokenizer."""
    import jax
    import numpy as np

    from mwmjax.tokenizer import resolve_tokenizer

    base, cfgs = _paradigm_configs(tmp_path, Path(shipped.ASSETS) / "world64" / "stage1.safetensors")
    tok = cfgs["fine-tune"].tokenizer
    assert tok.kind == "vae" and Path(tok.vae_path) == tmp_path / "tokenizer"
    params, tok_cfg = resolve_tokenizer(tok)
    assert tok_cfg.vae == base.tok_cfg.vae
    a, b = jax.tree.leaves(params), jax.tree.leaves(base.tok_params)
    assert len(a) == len(b) and all(np.array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32)) for x, y in zip(a, b))


def test_stage1_refuses_an_init_model_of_another_architecture(tmp_path):
    from mwmjax.config import override
    from mwmjax.errors import MWMError
    from mwmjax.train import loop

    _, cfgs = _paradigm_configs(tmp_path, Path(shipped.ASSETS) / "demo" / "stage1.safetensors")
    cfg = override(cfgs["fine-tune"], "model.depth=1")
    with pytest.raises(MWMError, match="init.world_model .* the config's model section asks for"):
        loop.train("stage1", cfg, tmp_path / "ft", max_steps=1, progress=False)


def test_a_saved_row_is_reused_only_for_its_own_key(tmp_path):
    from mwmjax.demo.run import cached_row

    calls = []

    def evaluate(value):
        calls.append(value)
        return {"lpips": {"1s": value}}

    path = tmp_path / "row.json"
    row, when = cached_row({"model": "a"}, path, lambda: evaluate(0.25), log=lambda *a: None)
    assert row == {"lpips": {"1s": 0.25}} and calls == [0.25]
    assert cached_row({"model": "a"}, path, lambda: evaluate(0.5), log=lambda *a: None) == (row, when)
    assert calls == [0.25]  # reused, not evaluated
    assert cached_row({"model": "b"}, path, lambda: evaluate(0.5), log=lambda *a: None)[0] == {"lpips": {"1s": 0.5}}
    assert calls == [0.25, 0.5] and json.loads(path.read_text())["key"] == {"model": "b"}
