"""Planning quality, the paper's Table III protocol: CEM towards the frame `len_traj` ahead on a
held-out split; ATE, RPE (translation), final position and yaw errors as NWM computes them
(positions in the dataset's spacing units). Writes plan.json, plan.md, candidates and path plots.

Each batch of episodes is planned with its own key (`fold_in(seed key, batch index)`), so in a
run of several processes each can plan its own run of the batches (`common.process_batches`) and
the gathered results are one process's; process 0 writes them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import distributed, stats
from mwmjax import metrics as M
from mwmjax.data.samples import PlanningSamples
from mwmjax.data.transforms import to_uint8
from mwmjax.evaluate.common import (
    encode_jit,
    gather_lists,
    markdown_table,
    process_batches,
    select_rows,
    summary,
    timed,
)
from mwmjax.evaluate.figures import GREEN, RED, candidates_figure, trajectory_plot, write_png
from mwmjax.files import write_json, write_text
from mwmjax.geometry import wrap_angle
from mwmjax.model import WorldModel
from mwmjax.planning.cem import CEMConfig, CEMResult, Planner, plan_deltas
from mwmjax.planning.rollout import decode_frames, plan_path
from mwmjax.planning.scorers import as_scorer


def plan_metrics(pred_positions, pred_yaw, gt_actions, goal_pose) -> dict:
    """NWM's Table III numbers per episode: ATE and RPE (translation, delta 1 frame, identity
    orientations, no alignment) of the planned vs true positions, final position error and
    |wrapped yaw error| to the goal. pred_positions (E, L, 2), pred_yaw (E,), gt_actions (E, L, 3),
    goal_pose (E, 3), xy in spacing units."""
    pp, gt = np.asarray(pred_positions, np.float64), np.asarray(gt_actions, np.float64)
    goal = np.asarray(goal_pose, np.float64)
    e = np.asarray(pred_yaw, np.float64) - goal[:, 2]
    return {"ate": M.ate(gt[..., :2], pp), "rpe_trans": M.rpe(gt[..., :2], pp)[0],
            "final_pos_error": np.linalg.norm(pp[:, -1] - goal[:, :2], axis=-1),
            "final_yaw_error": np.abs(wrap_angle(e))}


def eval_plan(wm: WorldModel, ds, cem: CEMConfig, *, scorer, batch_size: int = 8, max_samples: int | None = None,
              seed: int = 0, figures: int = 3, out_dir=None, spec=None, model_name: str = "model", log=print) -> dict:
    """NWM's planning evaluation (Table III) on an NWM-format split (see the module doc);
    model_name: what the figures' titles call the model."""
    spec = spec or getattr(ds, "spec", None) or wm.spec
    builder = PlanningSamples(spec, context_size=wm.cfg.context_size, goal_offset=cem.len_traj, len_traj_pred=cem.len_traj)
    skipped: list[str] = []
    rows = select_rows(builder.index(ds, on_bad="skip", skipped=skipped), max_samples)
    cem = dataclasses.replace(cem, keep_latents=True)
    scorer = as_scorer(scorer)
    encode = encode_jit(wm)
    decode = jax.jit(lambda w, z: decode_frames(w, z))
    per = {k: [] for k in ("ate", "rpe_trans", "final_pos_error", "final_yaw_error", "score", "positions", "yaw")}
    planner, mine = None, {"call_s": [], "compile_s": [], "figs": []}
    key = jax.random.PRNGKey(seed)
    for bi, batch, n in process_batches(ds, builder, rows, batch_size):  # this process's share
        ctx = encode(wm, jnp.asarray(batch["obs"]))
        goal = jnp.asarray(batch["goal"])
        k = jax.random.fold_in(key, bi)
        if planner is None:
            planner = Planner(wm, cem, scorer, ctx, goal)
            mine["compile_s"].append(planner.compile_s)
        r, dt = timed(planner, wm, ctx, goal, k)
        mine["call_s"].append(dt)
        m = plan_metrics(r.positions[:n], r.yaw[:n], batch["actions"][:n], batch["goal_pose"][:n])
        for name, v in m.items():
            per[name] += np.asarray(v).tolist()
        per["score"] += np.asarray(r.score[:n]).tolist()
        per["positions"] += np.asarray(r.positions[:n]).tolist()
        per["yaw"] += np.asarray(r.yaw[:n]).tolist()
        first = bi * batch_size  # the episodes before this batch (every earlier batch is full)
        for j in range(max(0, min(figures - first, n))):  # the first `figures` episodes are drawn
            mine["figs"].append(_plan_figures(
                wm, decode, r, j, batch, cem, spec, scorer, {k: v[j] for k, v in m.items()},
                f"{model_name} | CEM with {cem.sampler.name} | plan {cem.len_traj} steps ({cem.len_traj / spec.fps:g} s) "
                f"| episode {first + j + 1}"))
        log(f"{distributed.tag()}plan eval: batch {bi + 1}/{-(-len(rows) // batch_size)}")
    every = gather_lists(per | mine)  # every process's, in the order of the batches
    per = {k: every[k] for k in per}
    steady, figs = every["call_s"], every["figs"]
    results = {"protocol": "plan", "dataset": spec.name, "num_episodes": int(len(rows)), "skipped": skipped,
               "units": "xy in dataset spacing units (NWM's), yaw in radians", "cem": cem_dict(cem),
               "metrics": {k: summary(v) for k, v in per.items() if k not in ("positions", "yaw")}, "per_episode": per,
               "timing": {"compile_s": every["compile_s"][0], "ms_per_plan_call": 1000 * float(np.mean(steady)),
                          "ms_per_call": [1000 * float(t) for t in steady],  # in the order of the batches
                          "ms_per_plan_call_ci95": stats.mean_ci(1000 * np.asarray(steady))["ci95"],
                          "episodes_per_call": batch_size, "ms_per_episode": 1000 * float(np.mean(steady)) / batch_size}}
    if out_dir is not None and distributed.is_writer():
        out = Path(out_dir)
        results["figures"] = []
        for i, (cand, traj) in enumerate(figs):
            results["figures"].append(write_png(out / f"plan_candidates_{i}.png", cand).name)
            results["figures"].append(write_png(out / f"plan_paths_{i}.png", traj).name)
        write_json(out / "plan.json", results)
        write_text(out / "plan.md", plan_markdown(results))
    return results


def cem_dict(cem: CEMConfig) -> dict:
    d = dataclasses.asdict(cem)
    d["sampler"] = cem.sampler.name
    return d


def score_label(scorer) -> str:
    """What a scorer's numbers are, for figures: its `label` ("−LPIPS to goal"), else its type."""
    return getattr(scorer, "label", None) or f"score ({type(scorer).__name__})"


def candidates_of(wm, decode, r: CEMResult, j: int, goal: np.ndarray, cem: CEMConfig, scorer, title: str,
                  tiles: int = 12):
    """The candidates figure of episode j of a CEM result kept with its latents, in `tiles`
    tiles: the goal image, the executed plan (select "mean": the refit mean's final rollout, a
    tile of its own; select "best": the best candidate, framed) and the best candidates of the
    last iteration by score, the elites framed. goal (H, W, 3) in [−1, 1]."""
    own_tile = cem.select == "mean" and cem.final_rollout
    scores = np.asarray(r.scores[j])
    order = np.argsort(-scores, kind="stable")[:tiles - 1 - own_tile]  # order[0] is argmax: the "best" plan
    imgs = np.asarray(decode(wm, r.latents[j, 0, jnp.asarray(order)]))  # repeat 0's frame of each
    elite = set(np.asarray(r.elite[j]).tolist())
    chosen = plan = None
    if cem.select == "best":
        chosen = 0
    elif own_tile:
        plan = (to_uint8(np.asarray(decode(wm, r.terminal[j]))), float(r.score[j]))
    notes = [f"{cem.num_samples} candidates, top-{cem.topk} elites, {cem.iterations} iteration(s); the {len(order)} "
             f"best of the last iteration shown, ranked by score"]
    if cem.repeats > 1:
        notes.append(f"frames: repeat 1 of {cem.repeats}; scores: the {cem.aggregate} over the {cem.repeats} repeats")
    return candidates_figure(to_uint8(goal), to_uint8(imgs), scores[order].tolist(), score_label=score_label(scorer),
                             ranks=list(range(1, len(order) + 1)), chosen=chosen, plan=plan,
                             elite=[i for i, o in enumerate(order) if int(o) in elite], title=title, notes=notes)


def _plan_figures(wm, decode, r: CEMResult, j: int, batch: dict, cem: CEMConfig, spec, scorer, m: dict, title: str):
    """(candidates figure, start-frame path plot) for episode j of a CEM result; m: its plan_metrics."""
    cand = candidates_of(wm, decode, r, j, batch["goal"][j], cem, scorer, title)
    amin, amax = tuple(spec.action_min), tuple(spec.action_max)
    d = plan_deltas(r.samples[j], cem.len_traj, None, amin, amax)
    pos, _ = plan_path(d, None, amin, amax)
    elite = np.asarray(pos)[np.asarray(r.elite[j])]
    unit = spec.metric_waypoint_spacing
    traj = trajectory_plot({"true path": batch["actions"][j][:, :2], "plan": np.asarray(r.positions[j])},
                           {"true path": GREEN, "plan": RED}, extra=list(elite), extra_label="elite candidates",
                           dashed=("plan",), goal_xy=batch["goal_pose"][j][:2], unit_m=unit,
                           title=[title, f"final error {float(m['final_pos_error']) * unit:.2f} m (the plan's last "
                                         f"waypoint to the goal), ATE {float(m['ate']) * unit:.2f} m"])
    return cand, traj


def plan_markdown(results: dict) -> str:
    m = results["metrics"]
    rows = [[k, v["mean"], v["std"], v["n"]] for k, v in m.items()]
    c = results["cem"]
    t = results["timing"]
    return (f"# Planning evaluation — {results['dataset']}, {results['num_episodes']} episodes\n\n"
            f"CEM: {c['num_samples']} samples, top-{c['topk']}, {c['iterations']} iteration(s), {c['repeats']} repeat(s) "
            f"({c['aggregate']}), {c['len_traj']} steps, {c['sampler']}, refit {c['refit']}. Units: {results['units']}.\n\n"
            + markdown_table(["metric", "mean", "std", "n"], rows)
            + f"\nTime: compile {t['compile_s']:.2f} s, {t['ms_per_plan_call']:.1f} ms per plan call of "
              f"{t['episodes_per_call']} episodes ({t['ms_per_episode']:.1f} ms per episode).\n")
