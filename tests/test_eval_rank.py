"""mwmjax.evaluate.ranking and `mwm eval rank`: the true candidate is the ground truth (its path
is the true poses), perturbations are fixed by the seed and the sample, a sample's result does
not depend on its batch, the report's numbers follow from its per-episode values, and the
command runs on a tiny dataset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mwmjax import evaluate as E
from mwmjax.data.actions import get_action
from mwmjax.data.nwm_format import ArrayDataset
from mwmjax.data.samples import PlanningSamples
from mwmjax.dataset_spec import load_dataset_spec
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.model import save_model
from mwmjax.planning.rank import RankConfig
from mwmjax.planning.scorers import PixelScorer
from mwmjax.sim.world import WorldConfig

from models import tiny_model

SIM = load_dataset_spec("sim")
WCFG = WorldConfig(size=12)
CFG = E.RankEvalConfig(num_candidates=4, len_traj=3, perturb=(0.2, 0.2, 0.2), rank=RankConfig(sampler=SamplerConfig("ddim", 2)))


@pytest.fixture(scope="module")
def ds():
    from mwmjax.sim.synth import synth_arrays

    frames, poses = synth_arrays(0, 3, 24, image_size=32, world_config=WCFG)
    return ArrayDataset(frames, poses)


def test_true_candidate_retraces_the_true_poses(ds):
    b = PlanningSamples(SIM, context_size=4, goal_offset=3, len_traj_pred=3)
    acts = np.stack([b.sample(ds, r)["actions"] for r in b.index(ds)[:5]])
    d = E.true_deltas(acts, SIM)
    pos, yaw = get_action(d, SIM.action_min, SIM.action_max)
    np.testing.assert_allclose(pos, acts[..., :2], rtol=1e-5, atol=1e-5)
    final = np.arctan2(np.sin(yaw), np.cos(yaw))
    np.testing.assert_allclose(np.cos(final - acts[:, -1, 2]), 1.0, atol=1e-6)  # the same heading


def test_perturbations_are_fixed_by_seed_and_sample():
    truth = np.random.default_rng(0).normal(size=(3, 3)).astype(np.float32)
    c, at = E.perturbed_candidates(truth, CFG, 2, 7)
    c2, at2 = E.perturbed_candidates(truth, CFG, 2, 7)
    np.testing.assert_array_equal(c, c2)
    assert at == at2 and c.shape == (4, 3, 3)
    np.testing.assert_array_equal(c[at], truth)
    off = np.delete(c, at, axis=0) - truth
    assert np.all(np.abs(off).min(axis=(1, 2)) > 0)
    np.testing.assert_allclose(off, np.broadcast_to(off[:, :1], off.shape), atol=1e-6)  # one offset per candidate
    c3, _ = E.perturbed_candidates(truth, CFG, 2, 8)
    assert not np.allclose(c3, c)
    with pytest.raises(MWMError, match="num_candidates"):
        E.RankEvalConfig(num_candidates=1)


def test_eval_rank_is_batch_independent_and_self_consistent(ds, tmp_path):
    wm = tiny_model()
    a = E.eval_rank(wm, ds, dataclasses.replace(CFG, batch_size=2, max_samples=3), scorer=PixelScorer(),
                    out_dir=tmp_path, spec=SIM, log=lambda *_: None)
    b = E.eval_rank(wm, ds, dataclasses.replace(CFG, batch_size=3, max_samples=3), scorer=PixelScorer(),
                    spec=SIM, log=lambda *_: None)
    for k in ("truth_score", "others_mean_score"):
        np.testing.assert_allclose(a["per_episode"][k], b["per_episode"][k], rtol=1e-5, atol=1e-6)
    assert a["per_episode"]["hit"] == b["per_episode"]["hit"] and a["num_episodes"] == 3
    per = a["per_episode"]
    assert a["chance"] == 0.25 and a["top1"]["mean"] == pytest.approx(np.mean(per["hit"]))
    assert all(1 <= r <= 4 for r in per["truth_rank"])
    assert [h == 1.0 for h in per["hit"]] == [r == 1 for r in per["truth_rank"]]
    hit_claim = a["claims"][0]
    assert hit_claim["n"] == 3 and hit_claim["diff"] == pytest.approx(np.mean(per["hit"]) - 0.25)
    assert hit_claim["verdict"] in ("holds", "does not hold", "inconclusive")
    assert {"rank.json", "rank.md"} <= {p.name for p in tmp_path.iterdir()}
    assert "truth ranked first" in (tmp_path / "rank.md").read_text()


def test_eval_rank_split_over_two_processes_is_the_one_process_eval(ds, as_process_0_of_2):
    """Process 0 of 2 ranks batch 0 of 3, process 1 batches 1 and 2 (each sample with its own
    keys): the gathered results are one process's (timings apart)."""
    wm = tiny_model()
    cfg = dataclasses.replace(CFG, batch_size=1, max_samples=3)
    run = lambda: E.eval_rank(wm, ds, cfg, scorer=PixelScorer(), spec=SIM, log=lambda *_: None)  # noqa: E731
    two, one = as_process_0_of_2(run), run()
    assert two.pop("timing")["episodes_per_call"] == one.pop("timing")["episodes_per_call"] == 1
    assert two == one and len(one["per_episode"]["hit"]) == 3


def test_mwm_eval_rank_command(tmp_path):
    from data_tools.synth import synthesize
    from mwmjax.cli import main

    synthesize(tmp_path / "data", seed=1, num_traj=2, traj_len=20, image_size=32, world_config=WCFG)
    save_model(tmp_path / "m.safetensors", tiny_model())
    assert main(["eval", "rank", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "data"),
                 "--split", "train", "--lpips-weights", "random", "--num-candidates", "3", "--len-traj", "2",
                 "--sampler", "ddim2", "--batch-size", "2", "--max-samples", "2", "--out", str(tmp_path / "r")]) == 0
    res = json.loads((tmp_path / "r" / "rank.json").read_text())
    assert res["num_episodes"] == 2 and res["num_candidates"] == 3 and res["chance"] == pytest.approx(1 / 3)
    assert res["rank"]["sampler"] == "DDIM 2" and res["lpips_weights"].startswith("random")
    assert len(res["per_episode"]["hit"]) == 2 and (tmp_path / "r" / "rank.md").exists()
