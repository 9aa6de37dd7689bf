"""Image-goal navigation in the built-in world with the chosen actions executed by the simulated
robot: open loop (plan once, execute all L steps) and closed loop (MPC with a shrinking horizon:
execute `replan_every` steps, render what the robot sees, replan for the rest); SR with a Wilson
95 % interval, NE, collisions, time per plan. Writes nav.json, nav.md and top-down maps.

Episodes are planned `NavConfig.batch_size` at a time (None: all in one plan call), a short last
batch padded by repeating its last episode so that every batch runs one compiled program. Plan p
of a mode gives episode i the key split(fold_in(seed key, 1000·[closed loop] + p), E)[i], whatever
batch holds it, so two batch sizes differ only by the floating-point effects of the batch shape:
the model's sums round differently (by about 1e-7 in a score on the CPU), which can swap two
nearly tied CEM candidates, an elite and with it a plan. In a run of several processes each plans
its own run of the batches (`common.process_share`), and the gathered results are one process's
with the same batch size; process 0 writes them. Times per plan call are the mean over every
process's calls; the compile time is that of the first process with a batch."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import distributed, stats
from mwmjax import metrics as M
from mwmjax.data.transforms import from_uint8
from mwmjax.errors import MWMError
from mwmjax.evaluate.common import (
    batch_rows,
    encode_jit,
    gather_lists,
    markdown_table,
    process_share,
    summary,
    timed,
)
from mwmjax.evaluate.figures import BLUE, GREEN, RED, topdown_map, write_png
from mwmjax.evaluate.planning import candidates_of, cem_dict
from mwmjax.files import write_json, write_text
from mwmjax.geometry import action_to, plan_poses, to_world, wrap_angle
from mwmjax.model import WorldModel
from mwmjax.planning.cem import CEMConfig, Planner
from mwmjax.planning.rollout import decode_frames, model_image_hw
from mwmjax.planning.scorers import as_scorer
from mwmjax.sim.render import render_poses
from mwmjax.sim.robot import step_batch
from mwmjax.sim.synth import simulate_poses


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Image-goal navigation episodes in the built-in world.

    Episodes are cut from the scripted operator's drives (mwmjax.sim.synth): the context is the
    true frames at the last `context` poses, the goal is the frame `goal_offset` steps ahead
    (at least `min_goal_distance` m away, no collision on the way). success_radius: metres.
    closed loop replans every `replan_every` executed steps for the remaining steps. batch_size:
    episodes per plan call (None: all of them); a run of several processes needs one."""

    episodes: int = 16
    modes: tuple[str, ...] = ("open", "closed")
    replan_every: int = 2
    success_radius: float = 0.5
    min_goal_distance: float = 1.0
    seed: int = 0
    fov_deg: float = 90.0
    figures: int = 3
    traj_len: int = 48
    batch_size: int | None = None

    def __post_init__(self):
        for m in self.modes:
            if m not in ("open", "closed"):
                raise MWMError(f"nav mode must be 'open' or 'closed', got {m!r}")
        if self.episodes < 1 or self.replan_every < 1:
            raise MWMError("nav needs episodes >= 1 and replan_every >= 1")
        if self.batch_size is not None and self.batch_size < 1:
            raise MWMError(f"nav needs batch_size >= 1 (or None: every episode in one plan call), got {self.batch_size}")


def nav_episodes(world, nav: NavConfig, context_size: int, goal_offset: int) -> dict:
    """Episodes from operator drives: ctx_poses (E, ctx, 3), start (E, 3), goal (E, 3),
    true_path (E, goal_offset + 1, 3), world poses."""
    need = context_size - 1 + goal_offset + 1
    if nav.traj_len < need:
        raise MWMError(f"NavConfig.traj_len={nav.traj_len} is shorter than the {need} frames an episode needs")
    rng = np.random.default_rng(nav.seed)
    eps: list[tuple[np.ndarray, int]] = []
    for round_ in range(8):
        poses, hit = simulate_poses(world, nav.seed * 1000 + round_, max(2 * nav.episodes, 4), nav.traj_len)
        for i in range(len(poses)):
            ts = np.arange(context_size - 1, nav.traj_len - goal_offset)
            for t in np.roll(ts, -int(rng.integers(len(ts)))):
                a, b = t - context_size + 1, t + goal_offset
                if hit[i, a:b].any():
                    continue
                if np.linalg.norm(poses[i, b, :2] - poses[i, t, :2]) < nav.min_goal_distance:
                    continue
                eps.append((poses[i], int(t)))
                break
            if len(eps) == nav.episodes:
                break
        if len(eps) == nav.episodes:
            break
    if len(eps) < nav.episodes:
        raise MWMError(f"found only {len(eps)} of {nav.episodes} navigation episodes with a goal >= "
                       f"{nav.min_goal_distance} m away; lower --min-goal-distance or the episode count")
    ctx = np.stack([p[t - context_size + 1:t + 1] for p, t in eps])
    true = np.stack([p[t:t + goal_offset + 1] for p, t in eps])
    return {"ctx_poses": ctx, "start": true[:, 0], "goal": true[:, -1], "true_path": true}


def execute(world, start: np.ndarray, waypoints: np.ndarray, steps: int):
    """Drive each robot from start (E, 3) towards its world-frame waypoints (E, ≥steps, 3), one
    `robot.step` per waypoint. -> (poses (E, steps + 1, 3), collided (E, steps))."""
    poses, hits = [np.asarray(start, np.float32)], []
    for j in range(steps):
        a = action_to(jnp.asarray(poses[-1]), jnp.asarray(waypoints[:, j]))
        q, h = step_batch(world, jnp.asarray(poses[-1]), a)
        poses.append(np.asarray(q))
        hits.append(np.asarray(h))
    return np.stack(poses, 1), np.stack(hits, 1) if hits else np.zeros((len(start), 0), bool)


def check_processes(nav: NavConfig, several: bool) -> None:
    """Raise MWMError where a run of several processes (`several`) has no batch size to split its
    episodes by: one plan call of every episode cannot be split, and a process planning fewer
    episodes per call would round the scores differently."""
    if several and nav.batch_size is None:
        raise MWMError("`mwm eval nav` over several processes needs --batch-size N (NavConfig.batch_size), the same "
                       "for every process: each process plans its own batches of N episodes, and all the episodes in "
                       "one plan call cannot be split between processes (docs/distributed.md)")


def eval_nav(wm: WorldModel, world, cem: CEMConfig, nav: NavConfig = NavConfig(), *, scorer, out_dir=None,
             model_name: str = "model", log=print) -> dict:
    """Open- and closed-loop image-goal navigation in the built-in world (see the module doc);
    model_name: what the figures' titles call the model."""
    check_processes(nav, distributed.process_count() > 1)
    spec = wm.spec
    hw = model_image_hw(wm)
    L_ = cem.len_traj
    ep = nav_episodes(world, nav, wm.cfg.context_size, L_)
    e = len(ep["start"])
    bs = nav.batch_size or e
    scorer = as_scorer(scorer)
    cem = dataclasses.replace(cem, keep_latents=nav.figures > 0)
    encode = encode_jit(wm)
    decode = jax.jit(lambda w, z: decode_frames(w, z))
    goal_img = from_uint8(render_poses(world, ep["goal"], hw, nav.fov_deg, chunk=64))
    ctx_img = from_uint8(render_poses(world, ep["ctx_poses"], hw, nav.fov_deg, chunk=64))
    key = jax.random.PRNGKey(nav.seed)

    def plan_keys(mode: str, plan: int) -> jax.Array:
        """(E,) keys of every episode for a mode's plan `plan`: episode i's is row i, whatever batch holds it."""
        return jax.random.split(jax.random.fold_in(key, 1000 * (mode == "closed") + plan), e)

    plan_name = {"open": "open loop: plan", "closed": "closed loop: first plan"}
    head = f"{model_name} | CEM with {cem.sampler.name} | plan {L_} steps ({L_ / spec.fps:g} s)"
    mine: dict[str, list] = {"compile_s": [], "figs": []}
    mine |= {f"{mode}/{k}": [] for mode in nav.modes for k in ("final", "hits", "call_s")}
    planner, total = None, -(-e // bs)
    drawn = nav.figures if out_dir is not None else 0  # episodes drawn: the first ones, when written
    for bi in process_share(e, bs):  # this process's share of the batches
        idx, n = batch_rows(e, bs, bi)
        goal = jnp.asarray(goal_img[idx])
        if planner is None:
            planner = Planner(wm, cem, scorer, encode(wm, jnp.asarray(ctx_img[idx])), goal)
            mine["compile_s"].append(planner.compile_s)
        runs = {}
        for mode in nav.modes:
            keys = lambda p, m=mode, rows=jnp.asarray(idx): plan_keys(m, p)[rows]
            path, hits, planned, first, call_s = _navigate(wm, world, planner, encode, ctx_img[idx], ep["start"][idx],
                                                          goal, keys, L_ if mode == "open" else nav.replan_every,
                                                          nav.fov_deg)
            mine[f"{mode}/final"] += list(path[:n, -1])
            mine[f"{mode}/hits"] += list(hits[:n])
            mine[f"{mode}/call_s"] += call_s
            runs[mode] = (path, planned, first)
        for j in range(bi * bs, min(bi * bs + n, drawn)):
            mine["figs"].append(_episode_figures(wm, world, decode, runs, j, j - bi * bs, ep, goal_img[j], cem, scorer,
                                                 nav, head, plan_name))
        if total > 1:
            log(f"{distributed.tag()}nav eval: batch {bi + 1}/{total}")
    every = gather_lists(mine)  # every process's, in the order of the batches
    results: dict = {"protocol": "nav", "episodes": e, "goals": ep["goal"], "starts": ep["start"],
                     "nav": dataclasses.asdict(nav), "cem": cem_dict(cem), "units": "metres, radians",
                     "compile_s": every["compile_s"][0], "episodes_per_call": bs,
                     "start_distance": summary(np.linalg.norm(ep["goal"][:, :2] - ep["start"][:, :2], axis=-1)),
                     "modes": {}}
    for mode in nav.modes:
        final, hits = np.stack(every[f"{mode}/final"]), np.stack(every[f"{mode}/hits"])  # (E, 3), (E, L)
        ne = M.navigation_error(final[:, :2], ep["goal"][:, :2])
        succ = int(np.sum(ne <= nav.success_radius))
        lo, hi = stats.wilson(succ, e)
        call_ms = 1000 * float(np.mean(every[f"{mode}/call_s"]))  # over every process's plan calls
        results["modes"][mode] = {
            "success_rate": succ / e, "success_ci95": [lo, hi], "successes": succ,
            "success_per_episode": (ne <= nav.success_radius).astype(np.float64),
            "navigation_error": summary(ne), "ne_per_episode": ne, "final_poses": final,
            "collisions": hits.sum(1),
            "collisions_per_episode": summary(hits.sum(1)), "episodes_with_collision": float(np.mean(hits.any(1))),
            "plans_per_episode": _plans_per_episode(L_, L_ if mode == "open" else nav.replan_every),
            "ms_per_plan_call": call_ms, "ms_per_episode_plan": call_ms / bs,
            "final_yaw_error": summary(np.abs(wrap_angle(final[:, 2] - ep["goal"][:, 2]))),
        }
        log(f"nav eval ({mode} loop): SR {succ}/{e}, NE {float(np.mean(ne)):.3f} m")
    if out_dir is not None and distributed.is_writer():
        out = Path(out_dir)
        results["figures"] = [write_png(out / name, img).name for figs in every["figs"] for name, img in figs]
        write_json(out / "nav.json", results)
        write_text(out / "nav.md", nav_markdown(results))
    return results


def _plans_per_episode(len_traj: int, every: int) -> int:
    """Plans an episode of len_traj steps makes when it replans after every `every` executed steps."""
    return -(-len_traj // every)


def _navigate(wm: WorldModel, world, planner: Planner, encode, ctx_img, start, goal, keys, every: int, fov_deg: float):
    """One batch of B episodes in one mode: plan for the remaining steps, execute `every` of them,
    render what the robot sees, replan, until the planner's len_traj steps are done. ctx_img
    (B, ctx, H, W, 3) in [−1, 1] · start (B, 3) · goal (B, H, W, 3) · keys(p) -> (B,) keys of
    plan p. -> (executed poses (B, L + 1, 3), collided (B, L), each plan's world-frame waypoints
    [(B, steps left, 3)], the first plan's CEMResult, seconds per plan call)."""
    L_, b = planner.cfg.len_traj, len(start)
    hw = ctx_img.shape[2:4]
    frames = list(np.swapaxes(ctx_img, 0, 1))
    pose = np.asarray(start, np.float32)
    executed, collided, planned, plan_s, first = [pose], [], [], [], None
    done = 0
    while done < L_:
        n = L_ - done
        ctx = encode(wm, jnp.asarray(np.stack(frames[-wm.cfg.context_size:], 1)))
        r, dt = timed(planner, wm, ctx, goal, keys(len(plan_s)), n_steps=jnp.full((b,), n))
        plan_s.append(dt)
        first = r if first is None else first
        local = plan_poses(r.positions, r.deltas, wm.spec.metric_waypoint_spacing)
        wps = np.asarray(to_world(jnp.asarray(pose), local))
        planned.append(wps[:, :n])
        steps = min(every, n)
        poses, hits = execute(world, pose, wps, steps)
        executed += list(np.swapaxes(poses[:, 1:], 0, 1))
        collided.append(hits)
        pose = poses[:, -1]
        done += steps
        if done < L_:
            new = render_poses(world, poses[:, 1:], hw, fov_deg, chunk=64)
            frames += list(np.swapaxes(from_uint8(new), 0, 1))
    return np.stack(executed, 1), np.concatenate(collided, 1), planned, first, plan_s


def _episode_figures(wm, world, decode, runs: dict, j: int, row: int, ep: dict, goal, cem: CEMConfig, scorer,
                     nav: NavConfig, head: str, plan_name: dict) -> list:
    """[(file name, image)] of episode j, row `row` of its batch's runs {mode: (executed poses,
    planned waypoints, first CEMResult)}: its top-down map and its first plan's candidates."""
    colors = {"true path": GREEN, plan_name["open"]: (120, 160, 255), "open loop: executed": BLUE,
              plan_name["closed"]: (255, 150, 90), "closed loop: executed": RED}
    paths, outcome = {"true path": ep["true_path"][j]}, []
    for mode, (path, planned, _) in runs.items():
        ne = float(M.navigation_error(path[row:row + 1, -1, :2], ep["goal"][j:j + 1, :2])[0])
        paths[f"{mode} loop: executed"] = path[row]
        paths[plan_name[mode]] = np.concatenate([ep["start"][j:j + 1], planned[0][row]])
        outcome.append(f"{mode} loop: {'success' if ne <= nav.success_radius else 'failure'}, "
                       f"final error {ne:.2f} m")
    pts = np.concatenate([p[:, :2] for p in paths.values()])
    img = topdown_map(world, paths, colors, goal_xy=ep["goal"][j], goal_radius=nav.success_radius,
                      dashed=tuple(plan_name.values()), crop_to=pts, title=[f"{head} | episode {j + 1}"] + outcome)
    figs = [(f"nav_map_{j}.png", img)]
    mode0 = next(iter(runs))
    first = runs[mode0][2]
    if first.latents is not None:
        figs.append((f"nav_candidates_{j}.png", candidates_of(
            wm, decode, first, row, np.asarray(goal), cem, scorer,
            [f"{head} | episode {j + 1}", f"the first plan's candidates ({mode0} loop)"])))
    return figs


def nav_markdown(results: dict) -> str:
    rows = []
    for mode, m in results["modes"].items():
        lo, hi = m["success_ci95"]
        rows.append([f"{mode} loop", m["success_rate"], f"[{lo:.2f}, {hi:.2f}]", m["navigation_error"]["mean"],
                     m["collisions_per_episode"]["mean"], m["plans_per_episode"], m["ms_per_plan_call"],
                     m["ms_per_episode_plan"]])
    n = results["nav"]
    return (f"# Navigation in the built-in world — {results['episodes']} episodes\n\n"
            f"Goal {results['cem']['len_traj']} steps ahead on an operator's path (start distance "
            f"{results['start_distance']['mean']:.2f} m on average); success within {n['success_radius']} m; "
            f"closed loop replans every {n['replan_every']} steps. CEM compile {results['compile_s']:.2f} s; "
            f"{results['episodes_per_call']} episodes per plan call.\n\n"
            + markdown_table(["mode", "SR", "SR 95% CI", "NE (m)", "collisions / ep", "plans / ep",
                              "ms / plan call", "ms / episode plan"], rows))
