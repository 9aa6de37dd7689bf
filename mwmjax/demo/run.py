"""`run_demo`: the demo's models (the shipped world64 checkpoints, retrained, or the toy-size
pipeline), every row evaluated on the same held-out samples, the ablations as one sweep, and
report.md, metrics.json and the figures written into one folder."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

from mwmjax import config, shipped, stats
from mwmjax import evaluate as E
from mwmjax.config import override, with_value
from mwmjax.demo.claims import COPY, MEAN, claims, mwm_model, mwm_row, stage1_row
from mwmjax.demo.report import FIGURES, report_markdown
from mwmjax.diffusion import SamplerConfig
from mwmjax.errors import MWMError
from mwmjax.files import jsonable, write_json, write_text
from mwmjax.model import WorldModel, load_model
from mwmjax.planning.cem import CEMConfig
from mwmjax.planning.scorers import default_scorer
from mwmjax.train.config import RunConfig, dataset, load_config

ASSETS = shipped.ASSETS / "world64"
# The planner of every row: CEM sized for a CPU, scored by −LPIPS to the goal image (with the row's sampler).
DEMO_CEM = CEMConfig(num_samples=16, topk=4, iterations=1, repeats=1, aggregate="best", len_traj=8)


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """The demo's evaluation sizes and its planner (`cem`). The models and the data are the run
    configs' (mwmjax/configs/world64_*.yaml); `overrides` ("section.key=value") change the
    Stage I and ACC configs. `vae_configs` (with `vae_steps`) train the tokenizer for `retrain`,
    each continuing from the one before; none for a pixel tokenizer."""

    stage1_config: str = "world64_stage1"
    acc_config: str = "world64_acc"
    vae_configs: tuple[str, ...] = ("world64_vae_crops", "world64_vae")
    vae_steps: tuple[int | None, ...] = (None, 1200)  # the shipped tokenizer stopped at step 1200
    stage1_steps: int | None = None
    acc_steps: int | None = None
    # 256 rollouts, one per held-out trajectory: a 1-s difference to copy-last of about 0.02 LPIPS
    # needs about this many to decide (64 left it inconclusive, docs/world64.md)
    rollout_samples: int = 256
    test_traj: int | None = 256  # held-out trajectories recorded (None: the config's test split)
    rollout_batch: int = 32
    horizons: tuple[int, ...] = (1, 2, 4, 8, 16)  # seconds of NWM's 1-fps rollout: the paper's
    # the few-step regime: for each K, Stage I at DDIM K and MWM post-trained for K-step inference
    # (ACC's IC state from the K-step chain), inferred at K; 2 joins 5 once its adapter ships
    few_steps: tuple[int, ...] = (5,)
    plan_samples: int = 32
    plan_batch: int = 4  # planning episodes per timed call (the speed claim pairs the rows' calls)
    nav_episodes: int = 32
    replan_every: int = 4
    success_radius: float = 0.5
    ablation_steps: int = 100
    ablation_seeds: int = 3  # seeds per ablation variant (error bars over seeds)
    nav_rows: tuple[str, ...] = (stage1_row(5), mwm_row(5))  # rows navigated (the success claims')
    rollout_context: str = "pixel"  # NWM's rollout: each prediction decoded, clipped and re-encoded
    rollout_actions: str = "relative"  # Stage I's action meaning at every rollout step (as ACC trains)
    cem: CEMConfig = DEMO_CEM
    seed: int = 0
    overrides: tuple[str, ...] = ()

    def __post_init__(self):
        if len(self.vae_steps) != len(self.vae_configs):
            raise MWMError(f"DemoSettings.vae_steps needs one entry per vae config ({len(self.vae_configs)}), "
                           f"got {len(self.vae_steps)}")
        if not self.horizons or min(self.horizons) < 1:
            raise MWMError(f"DemoSettings.horizons must be whole seconds >= 1, got {self.horizons}")
        if not self.few_steps or min(self.few_steps) < 1 or 25 in self.few_steps:
            raise MWMError(f"DemoSettings.few_steps must be step counts >= 1 other than the baseline's 25, "
                           f"got {self.few_steps}")
        if self.plan_batch < 1 or self.plan_samples % self.plan_batch:
            raise MWMError(f"DemoSettings.plan_samples ({self.plan_samples}) must be a multiple of plan_batch "
                           f"({self.plan_batch} >= 1): every timed call plans a full batch")

    @property
    def rows(self) -> tuple[tuple[str, SamplerConfig], ...]:
        """(model, sampler) of every evaluated row: Stage I at DDIM 25, then for each K Stage I and
        MWM-K at DDIM K. MWM is ACC + ICSD with the paper's LPIPS loss (its variants are `--ablations`)."""
        rows = [("Stage I", SamplerConfig("ddim", 25))]
        for k in self.few_steps:
            rows += [("Stage I", SamplerConfig("ddim", k)), (mwm_model(k), SamplerConfig("ddim", k))]
        return tuple(rows)

    @property
    def num_future(self) -> int:
        """Frames rolled out: the longest horizon at the built-in world's 4 Hz."""
        return 4 * max(self.horizons)

    def configs(self) -> tuple[RunConfig, RunConfig]:
        """(Stage I run config, ACC run config) with the overrides applied."""
        return tuple(override(load_config(name), *self.overrides) for name in (self.stage1_config, self.acc_config))


QUICK = DemoSettings(
    stage1_config="demo_stage1", acc_config="demo_acc", vae_configs=(), vae_steps=(), test_traj=None,
    rollout_samples=4, rollout_batch=4, plan_samples=4, plan_batch=2, nav_episodes=4, replan_every=4, ablation_steps=3,
    few_steps=(5, 2), nav_rows=(stage1_row(5), mwm_row(5), stage1_row(2), mwm_row(2)),
    cem=dataclasses.replace(DEMO_CEM, num_samples=8, topk=3),
    overrides=("model={input_size: 16, patch_size: 2, in_channels: 12, hidden_size: 32, depth: 1, num_heads: 2, "
               "context_size: 4}",
               "data.image_size=32", "data.sim={seed: 0, num_traj: 8, traj_len: 80}", "data.num_workers=0",
               "train.steps=30", "train.warmup=5", "train.ema_decay=0.9", "acc.steps=4", "acc.batch_size=2",
               "acc.lora.r=4", "log={every: 5, sample_every: 0, ckpt_every: 1000}"),
)


def _own_latents(cfg: RunConfig, path: Path) -> RunConfig:
    """cfg with its latent cache (if it uses one) at path: the demo's files stay in its folder."""
    return with_value(cfg, "data.latents", str(path)) if cfg.data.latents else cfg


def train_models(out: Path, st: DemoSettings, progress: bool, log=print) -> dict:
    """The tokenizer (st.vae_configs, if any), Stage I, then ACC + ICSD with the demo configs, every
    file under `out`; ACC once per step count K of st.few_steps (its IC state from the K-step
    chain) -> {"Stage I": wm, mwm_model(K): wm for each K, "_runs": paths}."""
    from mwmjax.train import checkpoint, loop

    def train(stage: str, cfg: RunConfig, run_dir: Path, steps) -> dict:
        # an interrupted demo continues its runs bit for bit when rerun into the same folder
        resume = (run_dir / checkpoint.FILENAME).exists()
        return loop.train(stage, cfg, run_dir, resume=resume, max_steps=steps, progress=progress)

    s1, ac = st.configs()
    runs = {}
    for i, (name, steps) in enumerate(zip(st.vae_configs, st.vae_steps)):
        vc = load_config(name)
        if i:  # each phase continues from the one before
            vc = with_value(vc, "vae.init", runs[f"vae{i - 1}"])
        log(f"demo: tokenizer phase {i + 1} of {len(st.vae_configs)} ({name}, {steps or vc.vae.steps} steps)")
        runs[f"vae{i}"] = train("vae", vc, out / f"vae{i}", steps)["model"]
    s1, ac = _own_latents(s1, out / "stage1_latents.npz"), _own_latents(ac, out / "acc_latents.npz")
    if st.vae_configs:  # Stage I embeds this tokenizer in its model file; ACC uses the model's
        s1 = with_value(s1, "tokenizer.vae_path", runs[f"vae{len(st.vae_configs) - 1}"])
    log(f"demo: Stage I training ({s1.train.steps} steps in the config, running {st.stage1_steps or 'all'})")
    r1 = train("stage1", s1, out / "stage1", st.stage1_steps)
    runs["stage1"] = str(out / "stage1")
    models = {"Stage I": load_model(r1["model"])[0]}
    for k in st.few_steps:
        name = "acc" if k == 5 else f"acc_k{k}"
        log(f"demo: ACC + ICSD post-training for {k}-step inference (LPIPS loss)")
        acc_k = with_value(with_value(ac, "init.world_model", r1["model"]), "acc.train_steps", k)
        if k != 5:
            # truncate on the K-step sampler's own steps: MWM's subset {100, …, 900} is chosen for
            # DDIM 5 (whose 250, 500 and 749 lie in it); DDIM 2's steps {0, 999} lie outside it,
            # so an adapter trained there is never trained at the steps it infers with
            acc_k = _own_latents(with_value(acc_k, "acc.subset", "inference"), out / f"{name}_latents.npz")
        models[mwm_model(k)] = load_model(train("acc", acc_k, out / name, st.acc_steps)["model"])[0]
        runs[name] = str(out / name)
    return {**models, "_runs": runs}


# the demo's model rows, by their shipped names (mwmjax.shipped.MODELS)
SHIPPED = {"Stage I": "world64:stage1", "MWM": "world64:mwm"}


def shipped_models(few_steps: tuple[int, ...] = (5,)) -> dict:
    """The checkpoints that ship with the package: the Stage I model, and its ACC + ICSD adapter
    (LPIPS loss) for each step count of few_steps merged into it."""
    missing = [k for k in few_steps if mwm_model(k) not in SHIPPED]
    if missing:
        raise MWMError(f"no shipped MWM adapter for {', '.join(map(str, missing))}-step inference (shipped: "
                       f"{', '.join(SHIPPED)}): run `mwm demo --retrain`, or leave those step counts out of few_steps")
    models = {row: load_model(SHIPPED[row])[0] for row in ["Stage I"] + [mwm_model(k) for k in few_steps]}
    return {**models, "_manifest": json.loads((ASSETS / "manifest.json").read_text())}


def _rollout_row(run: dict) -> dict:
    """Means and per-sample values of rollout LPIPS and PSNR per horizon of one eval_rollout run."""
    hz = run["horizons"]
    return {"lpips": {h: hz[h]["lpips"]["mean"] for h in hz}, "psnr": {h: hz[h]["psnr"]["mean"] for h in hz},
            "lpips_values": {h: hz[h]["lpips"]["values"] for h in hz}, "psnr_values": {h: hz[h]["psnr"]["values"] for h in hz}}


def baseline_rows(rollout: dict) -> dict:
    """The copy-last-frame and mean-frame rows from an eval_rollout result (the same samples
    every model row is scored on)."""
    return {COPY: _rollout_row(rollout["runs"]["copy last frame"]), MEAN: _rollout_row(rollout["runs"]["mean frame"])}


def _rollout_config(st: DemoSettings, sampler: SamplerConfig) -> E.RolloutEvalConfig:
    """The demo's rollout evaluation: 1-fps rollouts scored at st.horizons on st.rollout_samples."""
    return E.RolloutEvalConfig(samplers=(sampler,), modes=("rollout",), rollout_fps=(1,), horizons_s=st.horizons,
                               num_future=st.num_future, batch_size=st.rollout_batch, max_samples=st.rollout_samples,
                               seed=st.seed, strips=2, context=st.rollout_context, actions=st.rollout_actions)


# what a row's evaluation depends on besides its model, sampler and navigate flag: a demo rerun into
# the same folder reuses each row evaluated with these (an interrupted run continues where it stopped)
ROW_SETTINGS = ("stage1_config", "overrides", "test_traj", "rollout_samples", "rollout_batch", "horizons",
                "plan_samples", "plan_batch", "nav_episodes", "replan_every", "success_radius", "rollout_context",
                "rollout_actions", "cem", "seed")


def _utc_now() -> str:
    """The time as ISO 8601 UTC to the second (such strings order as the times do)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def model_digest(wm: WorldModel) -> str:
    """sha256 of a world model's weights (CDiT and tokenizer)."""
    from mwmjax.train.builders import tree_digest

    return tree_digest({"params": wm.params, "tok": wm.tok_params})


def row_key(digest: str, sampler: SamplerConfig, st: DemoSettings, navigate: bool) -> dict:
    """The record a row's saved evaluation must match to be reused: ROW_SETTINGS, the sampler, the
    navigate flag and the model's `model_digest`."""
    return jsonable({"settings": {f: getattr(st, f) for f in ROW_SETTINGS}, "sampler": sampler.name, "navigate": navigate,
                     "model": digest})


def cached_row(key: dict, path: Path, evaluate, log=print) -> tuple[dict, str]:
    """(row, UTC time it was evaluated): the row saved at path if its key matches, else
    evaluate() written there (atomically) with the key."""
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("key") == key:
            log(f"demo: reusing {path} (evaluated {saved['evaluated']})")
            return saved["row"], saved["evaluated"]
        log(f"demo: {path} was evaluated with other settings or another model; evaluating again")
    row, when = jsonable(evaluate()), _utc_now()  # plain JSON values, as a reused row comes back
    write_json(path, {"key": key, "evaluated": when, "row": row})
    return row, when


def evaluate_row(wm: WorldModel, sampler: SamplerConfig, test_ds, world, lp, st: DemoSettings, out: Path,
                 log=print, nav: bool = True, navigate: bool = True, model_name: str = "model") -> dict:
    """Rollout LPIPS/PSNR per horizon; with nav, planning ATE/RPE and ms per plan (the planner
    `st.cem` with this sampler), and with navigate also navigation SR/NE/collisions, for one model
    (named `model_name` in the figures) and sampler."""
    ro = E.eval_rollout(wm, test_ds, _rollout_config(st, sampler), lpips=lp, out_dir=out, log=log,
                        model_name=model_name)
    if not nav:
        return row_of(ro)
    scorer = default_scorer(*lp)
    cem = dataclasses.replace(st.cem, sampler=sampler)
    pl = E.eval_plan(wm, test_ds, cem, scorer=scorer, batch_size=st.plan_batch, max_samples=st.plan_samples,
                     seed=st.seed, figures=1, out_dir=out, log=log, model_name=model_name)
    if not navigate:
        return row_of(ro, pl)
    nv = E.eval_nav(wm, world, cem, E.NavConfig(episodes=st.nav_episodes, modes=("open", "closed"),
                                                replan_every=st.replan_every, success_radius=st.success_radius,
                                                seed=st.seed + 1, figures=2, traj_len=48), scorer=scorer,
                    out_dir=out, log=log, model_name=model_name)
    return row_of(ro, pl, nv)


def _model_run(ro: dict) -> dict:
    """The model's run of an eval_rollout result with one sampler (the others are its baselines)."""
    return next(r for r in ro["runs"].values() if r["mode"] != "baseline")


def row_of(ro: dict, pl: dict | None = None, nv: dict | None = None) -> dict:
    """A demo row from its evaluations' results (eval_rollout's, eval_plan's and eval_nav's, as
    they also write them to rollout.json, plan.json and nav.json)."""
    run = _model_run(ro)
    row = _rollout_row(run)
    row.update(ms_per_rollout=run["ms_per_rollout"], rollout=ro)
    if pl is not None:
        row.update(ate=pl["metrics"]["ate"]["mean"], rpe=pl["metrics"]["rpe_trans"]["mean"], plan=pl,
                   ms_per_plan=pl["timing"]["ms_per_plan_call"], plan_call_ms=pl["timing"]["ms_per_call"],
                   ate_values=[float(v) for v in pl["per_episode"]["ate"]])
    if nv is not None:
        row["nav"] = nv
        for mode in ("open", "closed"):
            m = nv["modes"][mode]
            row[mode] = {"sr": m["success_rate"], "ci": m["success_ci95"], "successes": m["successes"],
                         "ne": m["navigation_error"]["mean"], "collisions": m["collisions_per_episode"]["mean"],
                         "ms_per_plan": m["ms_per_plan_call"], "plans_per_episode": m["plans_per_episode"],
                         "success_values": [float(v) for v in m["success_per_episode"]],
                         "ne_values": [float(v) for v in m["ne_per_episode"]]}
    return row


# name -> the ACC settings it changes (the demo's ACC config otherwise)
ABLATIONS = {"ACC loss L2 (pixels)": {"acc.loss": "pixel_l2"}, "ACC loss L1 (pixels)": {"acc.loss": "pixel_l1"},
             "ACC loss LPIPS": {"acc.loss": "lpips"}, "context x̂0 (MWM code)": {"acc.context_state": "x0"},
             "context re-noised x̂0 (MWM code's p_sample_skip)": {"acc.context_state": "renoised"},
             "context IC state (ICSD)": {"acc.context_state": "ic"},
             "truncation subset {100..900} (MWM code)": {"acc.subset": "reference"},
             "truncation subset DDIM-5 steps": {"acc.subset": "inference"}}
# ablation (iii), the paper's Table V: adapting the Stage I model to a world it has not seen, by
# Stage I fine-tuning, by ACC, or by both (half the updates each), at the same number of updates
PARADIGMS = ("no adaptation", "Stage I fine-tuning only", "ACC only", "fine-tuning + ACC")
SECOND_WORLD = 1  # the procedural world (and operator seed) of ablation (iii); the demo's own is 0


def _seed_rows(lpips_per_seed: list[dict], runs: list[str]) -> dict:
    """An ablation row from its seeds' {horizon: LPIPS}: the mean over seeds with the t-interval
    over seeds (None with one seed)."""
    hs = list(lpips_per_seed[0])
    return {"lpips": {h: float(np.mean([s[h] for s in lpips_per_seed])) for h in hs},
            "ci95": ({h: stats.mean_ci([s[h] for s in lpips_per_seed])["ci95"] for h in hs}
                     if len(lpips_per_seed) > 1 else None),
            "seeds": len(lpips_per_seed), "runs": runs}


def _scored(wms: list[WorldModel], names: list[str], test_ds, lp, st: DemoSettings, out: Path, log) -> list[dict]:
    """{horizon: LPIPS} of each model's rollouts at DDIM 5, all on the same held-out rollouts."""
    results = E.eval_rollout(wms, test_ds, _rollout_config(st, SamplerConfig("ddim", 5)), lpips=lp, names=names,
                             out_dir=out, log=log)
    return [_rollout_row(_model_run(res))["lpips"] for res in results]


def _ablations(base: WorldModel, base_file: Path, acc_cfg: RunConfig, test_ds, lp, st: DemoSettings, out: Path,
               progress, log) -> dict:
    """ACC loss L2 / L1 (on decoded pixels) / LPIPS, rollout context x̂0 / re-noised x̂0 /
    inference-consistent state and the truncation subset (MWM's {100, …, 900} vs the sampler's
    DDIM-5 steps): each post-trained from `base` (saved at base_file) for `ablation_steps` with
    `ablation_seeds` seeds as one `mwm sweep` (variants whose configs coincide with the base are
    trained once), and all the models scored together on the same rollouts (`eval_rollout` of the
    sequence of models).

    Returns {name: {"lpips": {horizon: mean over seeds}, "ci95": {horizon: t-interval over seeds}
    (None with one seed), "seeds": n, "runs": [sweep run names]}}, "Stage I only" first."""
    from mwmjax.train import sweep

    out.mkdir(parents=True, exist_ok=True)
    cfg = with_value(with_value(acc_cfg, "acc.steps", st.ablation_steps), "init.world_model", str(base_file))
    points, point_of = [], {}  # the distinct settings, and each variant's index among them
    for name, changes in ABLATIONS.items():
        full = config.to_dict(override(cfg, *(f"{k}={v}" for k, v in changes.items())))
        same = [i for i, (_, f) in enumerate(points) if f == full]
        point_of[name] = same[0] if same else len(points)
        if not same:
            points.append((changes, full))
    log(f"demo ablations: {len(ABLATIONS)} variants, {len(points)} distinct x {st.ablation_seeds} seeds as one sweep")
    sw_dir = out / "sweep"
    runs = sweep.run_sweep("acc", cfg, [c for c, _ in points], st.ablation_seeds, sw_dir,
                           resume=(sw_dir / "groups").exists(), progress=progress)["runs"]  # point-major, seeds within
    lpips_of = _scored([base] + [load_model(r["model"])[0] for r in runs], ["Stage I only"] + [r["name"] for r in runs],
                       test_ds, lp, st, out / "eval", log)
    res = {"Stage I only": _seed_rows(lpips_of[:1], [])}
    k = st.ablation_seeds
    for name in ABLATIONS:
        i = point_of[name]
        res[name] = _seed_rows(lpips_of[1 + i * k: 1 + (i + 1) * k], [r["name"] for r in runs[i * k:(i + 1) * k]])
    return res


def second_world(cfg: RunConfig, path: Path) -> RunConfig:
    """cfg recording its data in ablation (iii)'s second world: another procedural world
    (SECOND_WORLD) driven by other operators (train seed SECOND_WORLD, test SECOND_WORLD + 10000),
    its latent cache (if any) at path."""
    cfg = override(cfg, f"data.sim.world_seed={SECOND_WORLD}", f"data.sim.seed={SECOND_WORLD}")
    return _own_latents(cfg, path)


def paradigm_configs(base: WorldModel, base_file: Path, s1_cfg: RunConfig, acc_cfg: RunConfig, steps: int,
                     out: Path) -> dict:
    """The run configs of ablation (iii), each starting from base (saved at base_file) on the
    second world: "fine-tune" (Stage I for `steps` updates), "fine-tune half" (Stage I for
    steps // 2), "acc" (ACC for `steps`) and "acc half" (ACC for the rest; its init is set per
    fine-tuned run). Stage I fine-tunes with base's own tokenizer (a VAE embedded in the model
    file is written out to out/tokenizer for it), a warm-up of a tenth of the updates and the
    EMA's warm-up (its decay min(decay, (1 + n) / (10 + n))), so that its EMA weights move off
    base within a short run."""
    from mwmjax.checkpoints import diffusers

    tok = base.tok_cfg
    if tok.kind == "vae":
        folder = out / "tokenizer"
        if not (folder / "config.json").exists():
            diffusers.save_vae(folder, base.tok_params, tok.vae, sample_size=s1_cfg.data.image_size)
        tok = dataclasses.replace(tok, vae_path=str(folder))
    s1 = second_world(dataclasses.replace(s1_cfg, tokenizer=tok), out / "stage1_latents.npz")
    s1 = override(s1, f"init={{world_model: {base_file}}}", "train.ema_warmup=true")
    ac = second_world(with_value(acc_cfg, "init.world_model", str(base_file)), out / "acc_latents.npz")

    def s1_steps(n):
        return override(s1, f"train.steps={n}", f"train.warmup={n // 10}")

    return {"fine-tune": s1_steps(steps), "fine-tune half": s1_steps(steps // 2),
            "acc": with_value(ac, "acc.steps", steps), "acc half": with_value(ac, "acc.steps", steps - steps // 2)}


def _paradigm_ablation(base: WorldModel, base_file: Path, s1_cfg: RunConfig, acc_cfg: RunConfig, lp, st: DemoSettings,
                       out: Path, progress, log) -> dict:
    """Ablation (iii) on the second world, `ablation_seeds` seeds each, all scored on the same
    held-out rollouts of that world: the shipped Stage I as it is, fine-tuned by Stage I for
    `ablation_steps` updates, post-trained by ACC for as many, and fine-tuned for half of them then
    post-trained by ACC for the other half (seed i's ACC starts from seed i's fine-tuned model).

    Returns {"world_seed": SECOND_WORLD, "updates": ablation_steps, "rows": {name: row as in
    `_ablations` plus "train_s", the seconds spent training it} over PARADIGMS}."""
    from mwmjax.train import sweep

    out.mkdir(parents=True, exist_ok=True)
    cfgs = paradigm_configs(base, base_file, s1_cfg, acc_cfg, st.ablation_steps, out)
    k, timed = st.ablation_seeds, {}

    def trained(stage: str, name: str, grid: list[dict], seeds: int) -> list[dict]:
        d = out / name.replace(" ", "_")
        t0 = time.perf_counter()
        runs = sweep.run_sweep(stage, cfgs[name], grid, seeds, d, resume=(d / "groups").exists(), progress=progress)["runs"]
        timed[name] = time.perf_counter() - t0
        return runs

    log(f"demo ablation (iii): world {SECOND_WORLD}, {st.ablation_steps} updates per variant x {k} seeds")
    ft, acc_only, ft_half = (trained("stage1", "fine-tune", [{}], k), trained("acc", "acc", [{}], k),
                             trained("stage1", "fine-tune half", [{}], k))
    both = trained("acc", "acc half", [{"init.world_model": r["model"]} for r in ft_half], 1)
    groups = [ft, acc_only, both]
    test_ds, _ = dataset(cfgs["acc"].data, "test", num_traj=st.test_traj)
    runs = [r for g in groups for r in g]
    lpips_of = _scored([base] + [load_model(r["model"])[0] for r in runs], ["no adaptation"] + [r["name"] for r in runs],
                       test_ds, lp, st, out / "eval", log)
    res = {"no adaptation": {**_seed_rows(lpips_of[:1], []), "train_s": 0.0}}
    seconds = [timed["fine-tune"], timed["acc"], timed["fine-tune half"] + timed["acc half"]]
    i = 1
    for name, g, s in zip(PARADIGMS[1:], groups, seconds):
        res[name] = {**_seed_rows(lpips_of[i:i + len(g)], [r["name"] for r in g]), "train_s": s}
        i += len(g)
    return {"world_seed": SECOND_WORLD, "updates": st.ablation_steps, "rows": res}


def run_demo(out_dir="demo_report", *, quick: bool = False, retrain: bool = False, ablations: bool = False,
             settings: DemoSettings | None = None, progress: bool = True, log=print) -> dict:
    """Run the demo and write report.md, metrics.json and PNG figures into out_dir. `settings`
    replaces the evaluation sizes (default: QUICK with `quick`, else DemoSettings())."""
    from mwmjax import weights
    from mwmjax.lpips import canonical_net
    from mwmjax.sim.world import WorldConfig, make_world

    t0, started = time.perf_counter(), _utc_now()
    st = settings or (QUICK if quick else DemoSettings())
    s1cfg, acc_cfg = st.configs()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if acc_cfg.lpips.path is None and not weights.lpips_weights_path(canonical_net(acc_cfg.lpips.net)).exists():
        log("demo: fetching the LPIPS weights (mwm weights fetch lpips)")
        weights.fetch_lpips()
    lp = acc_cfg.lpips.load()
    if quick or retrain:
        models = train_models(out / "train", st, progress, log)
        source = ("toy-size pipeline trained in this run" if quick else "retrained in this run") + f" ({models['_runs']})"
    else:
        models = shipped_models(st.few_steps)
        source = f"shipped checkpoints ({ASSETS}; made by: {' && '.join(models['_manifest']['commands'])})"
    test_ds, _ = dataset(s1cfg.data, "test", num_traj=st.test_traj)
    world_seed = s1cfg.data.sim.world
    world = make_world(world_seed, WorldConfig())
    rows, evaluated, figures, captions = {}, {}, [], {}
    digests = {m: model_digest(models[m]) for m in dict.fromkeys(m for m, _ in st.rows)}
    for model_name, sampler in st.rows:
        name = f"{model_name} · {sampler.name}"
        log(f"demo: evaluating {name}")
        sub, wm, navigate = out / E.slug(name), models[model_name], name in st.nav_rows
        rows[name], evaluated[name] = cached_row(
            row_key(digests[model_name], sampler, st, navigate), sub / "row.json",
            functools.partial(evaluate_row, wm, sampler, test_ds, world, lp, st, sub, log=log, navigate=navigate,
                              model_name=model_name), log)
        for pattern, what in FIGURES.items():
            for p in sorted(sub.glob(pattern))[:1]:
                figures.append(str(p.relative_to(out)))
                captions[figures[-1]] = f"{name}: {what}"
    rows = {**baseline_rows(next(iter(rows.values()))["rollout"]), **rows}
    abl = paradigm = abl_s = None
    if ablations:
        from mwmjax.model import save_model

        t_abl, base, base_file = time.perf_counter(), models["Stage I"], out / "ablations" / "base_stage1.safetensors"
        if not base_file.exists():  # both ablations start from this file
            base_file.parent.mkdir(parents=True, exist_ok=True)
            save_model(base_file, base)
        abl = _ablations(base, base_file, _own_latents(acc_cfg, out / "ablations" / "acc_latents.npz"), test_ds, lp,
                         st, out / "ablations", progress, log)
        paradigm = _paradigm_ablation(base, base_file, s1cfg, acc_cfg, lp, st, out / "ablations" / "paradigm",
                                      progress, log)
        abl_s = time.perf_counter() - t_abl
    res = {"mode": "quick" if quick else ("retrain" if retrain else "shipped checkpoints"), "settings": dataclasses.asdict(st),
           "cem": config.to_dict(st.cem), "world_seed": world_seed, "models": source,
           "device": f"{jax.default_backend()} ({jax.device_count()} device)",
           "rows": {k: {kk: vv for kk, vv in v.items() if kk not in ("rollout", "plan", "nav")} for k, v in rows.items()},
           "details": {k: {kk: v[kk] for kk in ("rollout", "plan", "nav") if kk in v} for k, v in rows.items()},
           "started": started, "evaluated": evaluated, "ablations": abl, "paradigm": paradigm, "ablation_seconds": abl_s,
           "figures": figures, "captions": captions}
    res["claims"] = claims(res["rows"])
    res["seconds"] = time.perf_counter() - t0
    write_json(out / "metrics.json", res)
    write_text(out / "report.md", report_markdown(res))
    log(f"demo: wrote {out / 'report.md'} in {res['seconds']:.0f} s")
    return res


def check_finite(res: dict) -> list[str]:
    """Paths of every non-finite number in a demo result (the smoke test wants none)."""
    bad = []

    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{path}.{k}")
        elif isinstance(x, (list, tuple)):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        elif isinstance(x, (float, np.floating)) and not math.isfinite(float(x)):
            bad.append(path)

    walk(res, "")
    return bad
