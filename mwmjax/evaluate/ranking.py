"""Ranking evaluation: can the world model tell the true trajectory from perturbed ones? On a
held-out split, each sample's candidates are its true next `len_traj` steps and N − 1 seeded
perturbations of them (a constant offset drawn per candidate and added to every step); `planning.rank.rank`
scores each (−LPIPS of its predicted terminal frame to the true frame `len_traj` ahead) and the
report says how often the truth ranks first, against chance 1/N, with paired 95 % intervals
(mwmjax.stats). Writes rank.json and rank.md.

The candidates are fixed by (seed, trajectory, time) alone, and each sample has its own key, so a
sample's result does not depend on the batch it is in; the truth sits at a seeded position, so a
tie is never resolved in its favour. In a run of several processes each ranks its own run of the
batches (`common.process_batches`) and the gathered results are one process's; process 0 writes
them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwmjax import distributed, stats
from mwmjax.data.actions import angle_difference, get_delta, normalize_data
from mwmjax.data.samples import PlanningSamples
from mwmjax.errors import MWMError
from mwmjax.evaluate import common as C
from mwmjax.files import write_json, write_text
from mwmjax.model import WorldModel
from mwmjax.planning.rank import RankConfig, Ranker
from mwmjax.planning.scorers import as_scorer


@dataclasses.dataclass(frozen=True)
class RankEvalConfig:
    """num_candidates: N (the truth and N − 1 perturbations) · perturb: std of the per-candidate
    offset added to every step (normalised dx, dy; yaw in radians) · len_traj: steps per candidate
    (the goal is the frame that many steps ahead) · rank: how candidates are scored."""

    num_candidates: int = 8
    perturb: tuple[float, float, float] = (0.1, 0.1, 0.1)
    len_traj: int = 8
    batch_size: int = 8
    max_samples: int | None = None
    seed: int = 0
    rank: RankConfig = RankConfig()

    def __post_init__(self):
        if self.num_candidates < 2 or self.len_traj < 1 or self.batch_size < 1:
            raise MWMError("rank eval needs num_candidates >= 2, len_traj >= 1 and batch_size >= 1; got "
                           f"{self.num_candidates}, {self.len_traj}, {self.batch_size}")
        if len(self.perturb) != 3 or min(self.perturb) < 0 or max(self.perturb) <= 0:
            raise MWMError(f"perturb must be 3 non-negative stds (dx, dy, yaw), not all 0; got {self.perturb}")


def true_deltas(actions, spec) -> np.ndarray:
    """True future poses (..., L, 3) in the start frame (spacing units, `PlanningSamples`) -> the
    per-step normalised deltas (..., L, 3) the planner's candidates are (`get_action` of them gives
    the poses back)."""
    a = np.asarray(actions, np.float64)
    xy = normalize_data(get_delta(a[..., :2]), spec.action_min, spec.action_max)
    prev = np.concatenate([np.zeros_like(a[..., :1, 2]), a[..., :-1, 2]], axis=-1)
    return np.concatenate([xy, angle_difference(prev, a[..., 2])[..., None]], axis=-1).astype(np.float32)


def perturbed_candidates(truth, cfg: RankEvalConfig, traj: int, t: int) -> tuple[np.ndarray, int]:
    """truth (L, 3) -> (candidates (N, L, 3), index of the truth), fixed by (seed, traj, t)."""
    rng = np.random.default_rng([cfg.seed, int(traj), int(t)])
    n = cfg.num_candidates
    offsets = rng.normal(0.0, 1.0, (n - 1, 1, 3)) * np.asarray(cfg.perturb)
    cand = np.concatenate([truth[None], truth[None] + offsets.astype(np.float32)])
    at = int(rng.integers(n))
    order = np.concatenate([np.arange(1, at + 1), [0], np.arange(at + 1, n)])  # the truth moves to `at`
    return cand[order], at


def eval_rank(wm: WorldModel, ds, cfg: RankEvalConfig = RankEvalConfig(), *, scorer, out_dir=None, spec=None,
              log=print) -> dict:
    """How often `planning.rank.rank` puts the true trajectory first among perturbed ones (module doc)."""
    spec = spec or getattr(ds, "spec", None) or wm.spec
    builder = PlanningSamples(spec, context_size=wm.cfg.context_size, goal_offset=cfg.len_traj, len_traj_pred=cfg.len_traj)
    skipped: list[str] = []
    rows = C.select_rows(builder.index(ds, on_bad="skip", skipped=skipped), cfg.max_samples)
    if len(rows) < 1:
        raise MWMError(f"no planning samples of {cfg.len_traj} steps in this split (trajectories too short?)")
    scorer = as_scorer(scorer)
    encode = C.encode_jit(wm)
    key = jax.random.PRNGKey(cfg.seed)
    per = {k: [] for k in ("hit", "truth_rank", "truth_score", "others_mean_score", "truth_index")}
    ranker, mine = None, {"call_s": [], "compile_s": []}
    for bi, batch, n in C.process_batches(ds, builder, rows, cfg.batch_size):  # this process's share
        made = [perturbed_candidates(true_deltas(a, spec), cfg, tr, t)
                for a, tr, t in zip(batch["actions"], batch["traj"], batch["t"])]
        cand = jnp.asarray(np.stack([c for c, _ in made]))
        at = np.array([i for _, i in made])
        ctx = encode(wm, jnp.asarray(batch["obs"]))
        goal = jnp.asarray(batch["goal"])
        if ranker is None:
            ranker = Ranker(wm, cfg.rank, scorer, ctx, goal, cfg.num_candidates, cfg.len_traj)
            mine["compile_s"].append(ranker.compile_s)
        done = bi * cfg.batch_size  # the samples before this batch (every earlier batch is full)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(done, done + cfg.batch_size))
        r, dt = C.timed(ranker, wm, ctx, goal, cand, keys)
        mine["call_s"].append(dt)
        s = np.asarray(r.scores)[:n]
        ts = s[np.arange(n), at[:n]]
        others = np.where(np.arange(cfg.num_candidates)[None] == at[:n, None], np.nan, s)
        per["hit"] += (np.asarray(r.best)[:n] == at[:n]).astype(float).tolist()
        per["truth_rank"] += (1 + (s > ts[:, None]).sum(axis=1)).tolist()
        per["truth_score"] += ts.tolist()
        per["others_mean_score"] += np.nanmean(others, axis=1).tolist()
        per["truth_index"] += at[:n].tolist()
        log(f"{distributed.tag()}rank eval: batch {bi + 1}/{-(-len(rows) // cfg.batch_size)}")
    every = C.gather_lists(per | mine)  # every process's, in the order of the batches
    per = {k: every[k] for k in per}
    chance = 1.0 / cfg.num_candidates
    results = {"protocol": "rank", "dataset": spec.name, "num_episodes": int(len(rows)), "skipped": skipped,
               "num_candidates": cfg.num_candidates, "perturb": list(cfg.perturb), "len_traj": cfg.len_traj,
               "seed": cfg.seed, "rank": {**dataclasses.asdict(cfg.rank), "sampler": cfg.rank.sampler.name},
               "top1": C.summary(per["hit"]), "chance": chance, "mean_truth_rank": C.summary(per["truth_rank"]),
               "per_episode": per, "claims": _claims(per, chance),
               "timing": {"compile_s": every["compile_s"][0], "ms_per_rank_call": 1000 * float(np.mean(every["call_s"])),
                          "episodes_per_call": cfg.batch_size}}
    if out_dir is not None and distributed.is_writer():
        write_json(Path(out_dir) / "rank.json", results)
        write_text(Path(out_dir) / "rank.md", rank_markdown(results))
    return results


def _claims(per: dict, chance: float) -> list[dict]:
    """Paired statements (95 % t-intervals over the episodes; none with fewer than 2)."""
    hits = np.asarray(per["hit"])
    if hits.size < 2:
        return []
    out = []
    for claim, a, b in (("the truth ranks first more often than chance", hits, np.full(hits.shape, chance)),
                        ("the truth scores above the perturbations' mean",
                         per["truth_score"], per["others_mean_score"])):
        ci = stats.paired_ci(a, b)
        out.append({"claim": claim, **ci, "verdict": stats.verdict(ci, lower_is_better=False)})
    return out


def rank_markdown(results: dict) -> str:
    r, t = results["rank"], results["timing"]
    rows = [["truth ranked first", results["top1"]["mean"], results["chance"], results["top1"]["n"]],
            ["mean rank of the truth (1 = best)", results["mean_truth_rank"]["mean"],
             (results["num_candidates"] + 1) / 2, results["mean_truth_rank"]["n"]]]
    text = (f"# Ranking evaluation — {results['dataset']}, {results['num_episodes']} episodes\n\n"
            f"Candidates: the true {results['len_traj']} steps and {results['num_candidates'] - 1} perturbations "
            f"(per-candidate offset std {results['perturb']} on normalised dx, dy and yaw, seed {results['seed']}); "
            f"scored by {r['sampler']}, {r['repeats']} repeat(s) ({r['aggregate']}).\n\n"
            + C.markdown_table(["metric", "value", "chance", "n"], rows))
    if results["claims"]:
        text += "\n" + C.markdown_table(["claim", "paired difference [95% CI]", "verdict"], [
            [c["claim"], f"{c['diff']:+.4f} [{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}]", c["verdict"]]
            for c in results["claims"]])
    return text + (f"\nTime: compile {t['compile_s']:.2f} s, {t['ms_per_rank_call']:.1f} ms per rank call of "
                   f"{t['episodes_per_call']} episodes.\n")
