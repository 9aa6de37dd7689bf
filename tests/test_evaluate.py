"""mwmjax.evaluate: report files, figures, the Table III numbers, rollout evaluation (with the
rollout / time-mode consistency of common random numbers), planning evaluation, navigation
episodes really executed in the built-in world, and the `mwm eval` command."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from mwmjax import evaluate as E
from mwmjax import metrics as M
from mwmjax import stats
from mwmjax.data.nwm_format import ArrayDataset
from mwmjax.data.samples import PlanningSamples
from mwmjax.dataset_spec import load_dataset_spec
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSConfig
from mwmjax.model import save_model
from mwmjax.planning.cem import CEMConfig
from mwmjax.planning.scorers import PixelScorer
from mwmjax.sim.world import WorldConfig, make_world

from models import random_lpips

SIM = load_dataset_spec("sim")
S2 = SamplerConfig("ddim", 2)
WCFG = WorldConfig(size=12)




@pytest.fixture(scope="module")
def ds():
    from mwmjax.sim.synth import synth_arrays

    frames, poses = synth_arrays(0, 3, 24, image_size=32, world_config=WCFG)
    return ArrayDataset(frames, poses)


# ============================================================================ files and figures
def test_json_is_strict_and_atomic(tmp_path):
    p = E.write_json(tmp_path / "r.json", {"a": np.float32(1.5), "b": float("inf"), "c": np.arange(3), "d": [np.nan],
                                           "e": jnp.ones(2), "f": SIM})
    d = json.loads(p.read_text())
    assert d["a"] == 1.5 and d["b"] is None and d["c"] == [0, 1, 2] and d["d"] == [None] and d["e"] == [1.0, 1.0]
    assert d["f"]["name"] == "sim"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]  # no temporary file left behind


def test_plan_metrics_on_known_cases():
    gt = np.zeros((2, 4, 3))
    gt[..., 0] = np.arange(1, 5)
    goal = np.array([[4.0, 0, 0.1], [4.0, 0, 3.0]])
    off = gt[..., :2] + np.array([0.3, -0.4])  # a constant offset of norm 0.5
    m = E.plan_metrics(off, np.array([0.1 + 2 * math.pi, -3.0]), gt, goal)
    np.testing.assert_allclose(m["ate"], [0.5, 0.5])
    np.testing.assert_allclose(m["rpe_trans"], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m["final_pos_error"], [0.5, 0.5])
    np.testing.assert_allclose(m["final_yaw_error"], [0.0, 2 * math.pi - 6.0], atol=1e-9)  # wrapped


# ============================================================================ the programs
def test_eval_rollout(wm, ds, tmp_path):
    lp = (random_lpips(), LPIPSConfig())
    cfg = E.RolloutEvalConfig(samplers=(SamplerConfig("ddim", 2),), modes=("rollout", "time"), rollout_fps=(1,), horizons_s=(1, 2, 16),
                              num_future=8, batch_size=2, max_samples=3, strips=2)
    r = E.eval_rollout(wm, ds, cfg, lpips=lp, out_dir=tmp_path, spec=SIM)
    assert r["num_samples"] == 3
    roll, tm = r["runs"]["DDIM 2 rollout 1fps"], r["runs"]["DDIM 2 time"]
    assert list(roll["horizons"]) == ["1s", "2s"] and list(tm["horizons"]) == ["1s", "2s"]  # 16 s does not fit 8 frames
    # Equal draws: the first 1-fps rollout step and the 1 s time-mode jump are the same prediction.
    for metric in ("lpips", "psnr", "ssim"):
        assert roll["horizons"]["1s"][metric]["mean"] == pytest.approx(tm["horizons"]["1s"][metric]["mean"], rel=1e-5)
        assert roll["horizons"]["1s"][metric]["n"] == 3
    assert roll["horizons"]["2s"]["psnr"]["mean"] != pytest.approx(tm["horizons"]["2s"]["psnr"]["mean"], rel=1e-6)
    assert roll["horizons"]["1s"]["fid"]["fid"] is None and "Inception" in roll["horizons"]["1s"]["fid"]["reason"]
    assert r["dreamsim"]["dreamsim"] is None
    assert roll["ms_per_rollout"] > 0 and roll["compile_s"] > 0
    # one timed call per batch (2 of 3 samples), its mean and t-interval
    calls = roll["ms_per_rollout_calls"]
    assert len(calls) == 2 and roll["ms_per_rollout"] == pytest.approx(np.mean(calls))
    assert roll["ms_per_rollout_ci95"] == pytest.approx(stats.mean_ci(calls)["ci95"])
    files = {p.name for p in tmp_path.iterdir()}
    assert {"rollout.json", "rollout.md", "rollout_ddim_2_rollout_1fps.png", "rollout_ddim_2_time.png"} <= files
    assert json.loads((tmp_path / "rollout.json").read_text())["runs"]["DDIM 2 time"]["horizons"]["2s"]["frames"] == 8
    assert "| DDIM 2 time |" in (tmp_path / "rollout.md").read_text()
    with pytest.raises(MWMError, match="multiple"):
        E.eval_rollout(wm, ds, E.RolloutEvalConfig(samplers=(SamplerConfig("ddim", 2),), rollout_fps=(3,), num_future=8), spec=SIM)


def test_eval_rollout_baselines_on_the_same_samples(wm, ds, tmp_path):
    """Copy-last-frame and mean-frame are scored on the rows the model is, at its horizons; their
    per-sample values are recomputed here from the samples themselves, and the paired difference
    is the mean of the per-sample differences."""
    from mwmjax.data.samples import RolloutSamples
    from mwmjax.evaluate.common import select_rows

    lp = (random_lpips(), LPIPSConfig())
    cfg = E.RolloutEvalConfig(samplers=(SamplerConfig("ddim", 2),), modes=("rollout",), horizons_s=(1, 2), num_future=8, batch_size=2,
                              max_samples=3, strips=0)
    r = E.eval_rollout(wm, ds, cfg, lpips=lp, out_dir=tmp_path, spec=SIM)
    b = RolloutSamples(SIM, context_size=wm.cfg.context_size, num_future=8)
    samples = [b.sample(ds, row) for row in select_rows(b.index(ds), 3)]
    last = np.stack([s["obs"][-1] for s in samples])
    mean_img = E.mean_frame(ds, cfg.mean_frames)
    assert mean_img.shape == last.shape[1:]
    for h, f in (("1s", 4), ("2s", 8)):
        truth = np.stack([s["future"][f - 1] for s in samples])
        copy = r["runs"]["copy last frame"]["horizons"][h]
        want = np.minimum(np.asarray(M.psnr(jnp.asarray(last), jnp.asarray(truth))), M.PSNR_CAP_DB)
        np.testing.assert_allclose(copy["psnr"]["values"], want, rtol=1e-5)
        mean = r["runs"]["mean frame"]["horizons"][h]
        want = np.asarray(M.psnr(jnp.broadcast_to(jnp.asarray(mean_img), truth.shape), jnp.asarray(truth)))
        np.testing.assert_allclose(mean["psnr"]["values"], want, rtol=1e-5)
        model = r["runs"]["DDIM 2 rollout 1fps"]["horizons"][h]
        d = E.paired(r, "DDIM 2 rollout 1fps", "copy last frame", "lpips", h)
        assert d["n"] == 3
        assert d["diff"] == pytest.approx(np.mean(np.subtract(model["lpips"]["values"], copy["lpips"]["values"])), abs=1e-9)
    md = (tmp_path / "rollout.md").read_text()
    assert "| copy last frame |" in md and "| mean frame |" in md and 'Paired difference to "copy last frame"' in md


def test_eval_rollout_video(wm, ds, tmp_path):
    """--video: one MP4 per strip of the rollout-mode run, a frame per step after the start frame,
    readable by OpenCV; the LPIPS it shows at the scored horizons are the reported per-sample
    values, and the copy-last-frame LPIPS at every step is the metric of the newest context frame
    against that step's true frame, recomputed here from the samples."""
    import cv2

    from mwmjax.data.samples import RolloutSamples
    from mwmjax.evaluate.common import lpips_fn, select_rows

    lp = (random_lpips(), LPIPSConfig())
    cfg = E.RolloutEvalConfig(samplers=(SamplerConfig("ddim", 2),), modes=("rollout",), horizons_s=(2,), num_future=12, batch_size=2,
                              max_samples=3, strips=2, video=True)
    r = E.eval_rollout(wm, ds, cfg, lpips=lp, out_dir=tmp_path, spec=SIM, model_name="tiny")
    run = r["runs"]["DDIM 2 rollout 1fps"]
    assert [v["file"] for v in run["videos"]] == ["rollout_ddim_2_rollout_1fps_0.mp4", "rollout_ddim_2_rollout_1fps_1.mp4"]
    b = RolloutSamples(SIM, context_size=wm.cfg.context_size, num_future=12)
    samples = [b.sample(ds, row) for row in select_rows(b.index(ds), 3)][:2]
    score = lpips_fn(*lp)
    for i, v in enumerate(run["videos"]):
        cap = cv2.VideoCapture(str(tmp_path / v["file"]))
        shapes = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            shapes.append(f.shape)
        cap.release()
        assert len(shapes) == v["frames"] == 1 + 3  # the start, then 12 frames at 4 Hz in 1-s steps
        assert len(set(shapes)) == 1 and shapes[0][0] > 300 and shapes[0][1] > 500
        assert v["lpips_model"][1] == run["horizons"]["2s"]["lpips"]["values"][i]  # step 2 is the 2-s horizon
        assert v["lpips_copy"][1] == r["runs"]["copy last frame"]["horizons"]["2s"]["lpips"]["values"][i]
        s = samples[i]
        last = np.broadcast_to(s["obs"][-1], (2,) + s["obs"].shape[1:])
        for t in range(3):
            want = np.asarray(score(jnp.asarray(last), jnp.asarray(np.stack([s["future"][4 * t + 3]] * 2))))[0]
            assert v["lpips_copy"][t] == pytest.approx(float(want), rel=1e-5)
    assert "videos" not in r["runs"]["copy last frame"]
    with pytest.raises(MWMError, match="rollout"):
        E.RolloutEvalConfig(modes=("time",), video=True)


def test_eval_rollout_relative_actions(wm, ds):
    """"relative" feeds each stride's pose in the previous stride's frame (Stage I's meaning):
    the first step's action is NWM's summed delta, so the 1 s predictions agree and the 2 s ones
    do not."""
    kw = dict(samplers=(SamplerConfig("ddim", 2),), modes=("rollout",), horizons_s=(1, 2), num_future=8, batch_size=2, max_samples=2,
              strips=0, baselines=False)
    nwm = E.eval_rollout(wm, ds, E.RolloutEvalConfig(**kw), spec=SIM)["runs"]["DDIM 2 rollout 1fps"]["horizons"]
    rel = E.eval_rollout(wm, ds, E.RolloutEvalConfig(actions="relative", **kw), spec=SIM)["runs"]["DDIM 2 rollout 1fps"]
    np.testing.assert_allclose(rel["horizons"]["1s"]["psnr"]["values"], nwm["1s"]["psnr"]["values"], rtol=1e-5)
    assert not np.allclose(rel["horizons"]["2s"]["psnr"]["values"], nwm["2s"]["psnr"]["values"], rtol=1e-4)
    with pytest.raises(MWMError, match="actions"):
        E.RolloutEvalConfig(actions="absolute")


def test_psnr_cap():
    x = jnp.zeros((2, 4, 4, 3))
    assert np.isinf(np.asarray(M.psnr(x, x))).all()
    np.testing.assert_allclose(np.asarray(M.psnr(x, x, max_db=M.PSNR_CAP_DB)), 10 * np.log10(12 * 255.0**2), rtol=1e-6)
    y = x + 0.5  # 20·log10(2/0.5) = 12.04 dB, below the cap: unchanged
    np.testing.assert_allclose(np.asarray(M.psnr(x, y, max_db=M.PSNR_CAP_DB)), np.asarray(M.psnr(x, y)), rtol=0)


CEM = CEMConfig(num_samples=8, topk=3, iterations=1, repeats=2, len_traj=4, sampler=S2)


def test_eval_plan(wm, ds, tmp_path):
    r = E.eval_plan(wm, ds, CEM, scorer=PixelScorer(), batch_size=2, max_samples=3, figures=1, out_dir=tmp_path, spec=SIM)
    assert r["num_episodes"] == 3 and r["cem"]["num_samples"] == 8
    # The reported numbers are the metrics of the reported plans against the true paths.
    b = PlanningSamples(SIM, context_size=4, goal_offset=4, len_traj_pred=4)
    rows = E.select_rows(b.index(ds), 3)
    gt = np.stack([b.sample(ds, row)["actions"] for row in rows])
    goal = np.stack([b.sample(ds, row)["goal_pose"] for row in rows])
    pos = np.asarray(r["per_episode"]["positions"])
    np.testing.assert_allclose(r["per_episode"]["ate"], M.ate(gt[..., :2], pos), rtol=1e-6)
    np.testing.assert_allclose(r["per_episode"]["final_pos_error"], np.linalg.norm(pos[:, -1] - goal[:, :2], axis=-1), rtol=1e-5)
    assert r["metrics"]["ate"]["mean"] == pytest.approx(np.mean(r["per_episode"]["ate"]))
    assert r["timing"]["ms_per_plan_call"] > 0
    t = r["timing"]  # one timed call per batch, in order, with the t-interval of their mean
    assert t["ms_per_plan_call"] == pytest.approx(np.mean(t["ms_per_call"]))
    want = stats.mean_ci(t["ms_per_call"])["ci95"]
    assert t["ms_per_plan_call_ci95"] == (None if want is None else pytest.approx(want))
    files = {p.name for p in tmp_path.iterdir()}
    assert {"plan.json", "plan.md", "plan_candidates_0.png", "plan_paths_0.png"} <= files


def test_eval_plan_split_over_two_processes_is_the_one_process_eval(wm, ds, tmp_path, as_process_0_of_2):
    """Process 0 of 2 plans batch 0 of 3, process 1 batches 1 and 2 (each with its batch's key)
    and draws episode 2's figures: the gathered results and process 0's figures are one
    process's (timings apart)."""
    def run(out):
        return E.eval_plan(wm, ds, CEM, scorer=PixelScorer(), batch_size=1, max_samples=3, figures=2,
                           out_dir=out, spec=SIM, log=lambda *_: None)

    two, one = as_process_0_of_2(lambda: run(tmp_path / "two")), run(tmp_path / "one")
    assert two.pop("timing")["episodes_per_call"] == one.pop("timing")["episodes_per_call"] == 1
    assert two == one and len(one["per_episode"]["ate"]) == 3 and len(one["figures"]) == 4
    for f in one["figures"]:
        assert (tmp_path / "two" / f).read_bytes() == (tmp_path / "one" / f).read_bytes(), f


def test_execute_follows_a_true_path_exactly():
    world = make_world(0, WCFG)
    ep = E.nav_episodes(world, E.NavConfig(episodes=2, traj_len=24), 4, 4)
    poses, hits = E.execute(world, ep["start"], ep["true_path"][:, 1:], 4)
    np.testing.assert_allclose(poses[:, -1, :2], ep["goal"][:, :2], atol=1e-4)
    assert not hits.any()
    assert np.all(np.linalg.norm(ep["goal"][:, :2] - ep["start"][:, :2], axis=-1) >= 1.0)


def test_eval_nav_open_and_closed_loop(wm, tmp_path):
    world = make_world(0, WCFG)
    nav = E.NavConfig(episodes=2, replan_every=3, success_radius=0.6, traj_len=24, figures=1)
    r = E.eval_nav(wm, world, CEM, nav, scorer=PixelScorer(), out_dir=tmp_path)
    goals = np.asarray(r["goals"])
    for mode, plans in (("open", 1), ("closed", 2)):  # 4 steps, replanning after 3: two plans
        m = r["modes"][mode]
        assert m["plans_per_episode"] == plans
        final = np.asarray(m["final_poses"])
        ne = np.linalg.norm(final[:, :2] - goals[:, :2], axis=-1)
        np.testing.assert_allclose(m["ne_per_episode"], ne, rtol=1e-6)
        assert m["successes"] == int(np.sum(ne <= 0.6)) and m["success_rate"] == m["successes"] / 2
        assert m["success_ci95"] == pytest.approx(list(stats.wilson(m["successes"], 2)))
        assert m["ms_per_plan_call"] > 0 and all(c in (0, 1, 2, 3, 4) for c in m["collisions"])
    files = {p.name for p in tmp_path.iterdir()}
    assert {"nav.json", "nav.md", "nav_map_0.png", "nav_candidates_0.png"} <= files
    assert "| closed loop |" in (tmp_path / "nav.md").read_text()


def test_eval_nav_in_batches_is_the_eval_in_one_batch(wm):
    """4 episodes planned 2 at a time, open and closed loop: each episode has the keys it has in
    one batch of all 4, so its outcome is the same (its poses to float tolerance: the batch shape
    rounds the model's sums differently, see evaluate.nav). 3 episodes in batches of 2 (the last
    padded) are the first 3 of those 4 exactly: the padding changes nothing."""
    world = make_world(0, WCFG)

    def run(episodes, batch_size):
        nav = E.NavConfig(episodes=episodes, replan_every=3, success_radius=0.6, traj_len=24, figures=1,
                          batch_size=batch_size)
        return E.eval_nav(wm, world, CEM, nav, scorer=PixelScorer(), log=lambda *_: None)

    whole, halves, short = run(4, None), run(4, 2), run(3, 2)
    assert (whole["episodes_per_call"], halves["episodes_per_call"]) == (4, 2)
    np.testing.assert_array_equal(short["goals"], halves["goals"][:3])
    for mode in ("open", "closed"):
        a, b, c = (r["modes"][mode] for r in (whole, halves, short))
        np.testing.assert_allclose(b["final_poses"], a["final_poses"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(b["ne_per_episode"], a["ne_per_episode"], rtol=0, atol=1e-5)
        for k in ("success_per_episode", "collisions"):
            np.testing.assert_array_equal(b[k], a[k])
            np.testing.assert_array_equal(c[k], b[k][:3])
        for k in ("final_poses", "ne_per_episode"):
            np.testing.assert_array_equal(c[k], b[k][:3])
        assert a["plans_per_episode"] == b["plans_per_episode"] == c["plans_per_episode"]


# ============================================================================ the command
def test_mwm_eval_rollout_command(wm, tmp_path):
    from data_tools.synth import synthesize
    from mwmjax.cli import main

    synthesize(tmp_path / "data", seed=1, num_traj=3, traj_len=20, image_size=32, world_config=WCFG)
    save_model(tmp_path / "m.safetensors", wm)
    rc = main(["eval", "rollout", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "data"),
               "--split", "train", "--samplers", "ddim2", "--modes", "time,rollout", "--horizons", "1,2", "--num-future",
               "8", "--batch-size", "2", "--max-samples", "2", "--lpips-weights", "random", "--video",
               "--out", str(tmp_path / "out")])
    assert rc == 0
    res = json.loads((tmp_path / "out" / "rollout.json").read_text())
    assert res["lpips_weights"].startswith("random") and res["num_samples"] == 2
    assert res["runs"]["DDIM 2 time"]["horizons"]["2s"]["lpips"]["mean"] > 0
    assert res["model"] == str(tmp_path / "m.safetensors")  # the figures' titles name the model as given
    videos = [v["file"] for v in res["runs"]["DDIM 2 rollout 1fps"]["videos"]]
    assert len(videos) == 2 and all((tmp_path / "out" / v).stat().st_size > 0 for v in videos)
    assert "videos" not in res["runs"]["DDIM 2 time"]
    assert main(["eval", "rollout", "--model", str(tmp_path / "missing"), "--data", str(tmp_path / "data"),
                 "--out", str(tmp_path / "o2")]) == 2


def test_mwm_eval_plan_and_nav_commands_fast(wm, tmp_path):
    """The default-suite variant of the slow test below: one episode each, 4 candidates, 2 steps,
    one CEM configuration and batch shape for both commands (so one planner compilation)."""
    from data_tools.synth import synthesize
    from mwmjax.cli import main

    synthesize(tmp_path / "data", seed=1, num_traj=2, traj_len=20, image_size=32, world_config=WCFG)
    save_model(tmp_path / "m.safetensors", wm)
    common = ["--model", str(tmp_path / "m.safetensors"), "--lpips-weights", "random", "--num-samples", "4",
              "--topk", "2", "--len-traj", "2", "--repeats", "1", "--iterations", "1", "--sampler", "ddim2"]
    assert main(["eval", "plan", *common, "--data", str(tmp_path / "data"), "--split", "train", "--batch-size", "1",
                 "--max-samples", "1", "--figures", "1", "--out", str(tmp_path / "plan")]) == 0
    plan = json.loads((tmp_path / "plan" / "plan.json").read_text())
    assert plan["num_episodes"] == 1 and plan["cem"]["num_samples"] == 4 and plan["lpips_weights"].startswith("random")
    assert np.isfinite(plan["metrics"]["ate"]["mean"]) and plan["metrics"]["ate"]["mean"] >= 0
    assert (tmp_path / "plan" / "plan.md").exists()
    assert main(["eval", "nav", *common, "--synth-data", str(tmp_path / "data"), "--episodes", "1", "--modes", "open",
                 "--min-goal-distance", "0.3",
                 "--figures", "1", "--out", str(tmp_path / "nav")]) == 0
    nav = json.loads((tmp_path / "nav" / "nav.json").read_text())
    m = nav["modes"]["open"]
    assert set(nav["modes"]) == {"open"} and m["plans_per_episode"] == 1 and 0.0 <= m["success_rate"] <= 1.0
    assert (tmp_path / "nav" / "nav.md").exists()
    assert main(["eval", "plan", *common, "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "p2")]) == 2


@pytest.mark.slow
def test_mwm_eval_plan_and_nav_commands(wm, tmp_path):
    from data_tools.synth import synthesize
    from mwmjax.cli import main

    synthesize(tmp_path / "data", seed=1, num_traj=3, traj_len=24, image_size=32, world_config=WCFG)
    save_model(tmp_path / "m.safetensors", wm)
    common = ["--model", str(tmp_path / "m.safetensors"), "--lpips-weights", "random", "--num-samples", "6",
              "--topk", "2", "--len-traj", "4", "--sampler", "ddim2"]
    assert main(["eval", "plan", *common, "--data", str(tmp_path / "data"), "--split", "train", "--batch-size", "2",
                 "--max-samples", "2", "--repeats", "2", "--out", str(tmp_path / "plan")]) == 0
    assert json.loads((tmp_path / "plan" / "plan.json").read_text())["num_episodes"] == 2
    assert main(["eval", "nav", *common, "--synth-data", str(tmp_path / "data"), "--episodes", "2", "--iterations", "2",
                 "--out", str(tmp_path / "nav")]) == 0
    assert set(json.loads((tmp_path / "nav" / "nav.json").read_text())["modes"]) == {"open", "closed"}
