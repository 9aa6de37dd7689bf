"""The run config: one typed value for a training run, read from YAML, saved in its checkpoints.

Sections (YAML key: dataclass):
    stage      "stage1" | "acc" | "vae": which `mwm train` command the file is for (optional)
    seed       the run's seed: initialisation, data order and every per-step key
    model      cdit.CDiTConfig (`preset: CDiT-XL/2` may stand for its size fields)
    init       InitConfig: from scratch, NWM's checkpoint or a world model of an earlier run
    tokenizer  tokenizer.TokenizerConfig (an SD-VAE by its folder: kind vae, vae_path)
    data       DataConfig, with the built-in world's recordings in `data.sim` (SimDataConfig)
    train      stage1.Stage1Config (Stage I)
    acc        acc.ACCConfig (Stage II; its LoRA adapters in `acc.lora`)
    vae        train.vae.VAETrainConfig (`mwm train vae`: the tokenizer, its architecture in `vae.arch`)
    lpips      lpips.LPIPSWeights (the ACC and VAE losses, and the planner's scorer in `mwm demo`)
    log        LogConfig

A setting is one field of one of these dataclasses, with its default written there only; YAML,
`mwm train --set section.key=value` (`mwmjax.config.override`), the demo and the tests read it
from there. experiments/configs holds the paper's and CPU-sized runs, mwmjax/configs the configs
the package itself runs (`mwm demo`). `config.to_dict` writes the whole tree into every
checkpoint; resuming compares the sections that define the computation.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

from mwmjax import config
from mwmjax.cdit import CDiTConfig
from mwmjax.data import ArrayDataset, NWMFolderDataset
from mwmjax.data.nwm_format import ON_BAD
from mwmjax.dataset_spec import DatasetSpec, load_dataset_spec
from mwmjax.errors import MWMError
from mwmjax.lpips import LPIPSWeights
from mwmjax.tokenizer import TokenizerConfig
from mwmjax.train.acc import ACCConfig
from mwmjax.train.stage1 import Stage1Config
from mwmjax.train.vae import VAETrainConfig

STAGES = ("stage1", "acc", "vae")  # the registry's names (mwmjax.train.stages, which imports nothing of this)
SOURCES = ("nwm", "sim")


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Where the model starts: from scratch (nothing set), NWM's published checkpoint (`nwm`,
    its `which` weights: "ema" or "model") or a world model saved by an earlier run."""

    nwm: str | None = None
    which: str = "ema"
    world_model: str | None = None

    def __post_init__(self):
        if self.nwm and self.world_model:
            raise ValueError("init takes nwm or world_model, not both")
        if self.which not in ("ema", "model"):
            raise ValueError(f"init.which must be 'ema' or 'model', got {self.which!r}")


@dataclasses.dataclass(frozen=True)
class SimDataConfig:
    """Training data recorded on the fly in the built-in world (`data.source: sim`)."""

    seed: int = 0  # operator seed; the test split drives with seed + 10000 in the same world
    world_seed: int | None = None  # the procedural world (default: seed)
    num_traj: int = 32  # train trajectories (test: max(4, num_traj // 4))
    traj_len: int = 96  # frames per trajectory (4 Hz)

    @property
    def world(self) -> int:
        return self.seed if self.world_seed is None else self.world_seed


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where training samples come from and how they are cut (NWM's sample builders)."""

    source: str = "nwm"  # "nwm": an NWM-format folder at `root`; "sim": the built-in world (`sim`)
    root: str | None = None
    split: str = "train"
    dataset: str = "scand"  # dataset spec (name or YAML): action bounds, frame rate, CEM defaults
    image_size: int = 224
    on_bad: str = "skip"  # a bad trajectory or frame is skipped (and logged) or an error
    num_workers: int = 2  # prefetching threads
    # A file: encode the dataset once through the tokenizer, cache it there and train on latents
    # (ACC's LPIPS targets are then the decoded latents, as MWM's code compares).
    latents: str | None = None
    goals_per_obs: int = 4  # Stage I: goals per observation ...
    min_goal_offset: int = -64  # ... at frame offsets drawn from [min, max]
    max_goal_offset: int = 64
    len_traj_pred: int = 64  # Stage I's index stops this many frames before a trajectory's end
    num_future: int = 8  # ACC: future targets per sample ...
    window: int = 16  # ... chosen within this many frames ...
    gap: int | None = None  # ... at random sorted offsets (None, MWM's code) or every `gap` frames
    acc_actions: str = "relative"  # ACC actions: "relative" (Stage I's meaning, MWM's code) | "nwm" (NWM's deltas)
    sim: SimDataConfig = SimDataConfig()

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"data.source must be one of {SOURCES}, got {self.source!r}")
        if self.on_bad not in ON_BAD:
            raise ValueError(f"data.on_bad must be one of {ON_BAD}, got {self.on_bad!r}")


@dataclasses.dataclass(frozen=True)
class LogConfig:
    every: int = 10  # a metrics.jsonl row every N steps (and at the last)
    sample_every: int = 0  # a context | prediction | truth PNG every N steps (0: never)
    ckpt_every: int = 100  # a resumable checkpoint every N steps (and at the last)
    eval_every: int = 0  # call the runner's eval_fn every N steps (0: never)
    sample_steps: int = 5  # DDIM steps of Stage I's sample grids (ACC uses acc.train_steps)
    tensorboard: bool = False  # also write the metrics rows as TensorBoard event files in RUN/tensorboard/


@dataclasses.dataclass(frozen=True)
class RunConfig:
    stage: str | None = None
    seed: int = 0
    model: CDiTConfig = CDiTConfig()
    init: InitConfig = InitConfig()
    tokenizer: TokenizerConfig = TokenizerConfig()
    data: DataConfig = DataConfig()
    train: Stage1Config = Stage1Config()
    acc: ACCConfig = ACCConfig()
    vae: VAETrainConfig = VAETrainConfig()
    lpips: LPIPSWeights = LPIPSWeights()
    log: LogConfig = LogConfig()

    def __post_init__(self):
        if self.stage is not None and self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {self.stage!r}")


def shipped_config(name: str) -> Path:
    """The path of a config that ships inside the package (mwmjax/configs/<name>.yaml)."""
    stem = name[:-5] if name.endswith(".yaml") else name
    path = Path(str(resources.files("mwmjax") / "configs" / f"{stem}.yaml"))
    if not path.is_file():
        names = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise MWMError(f"config {name!r} is neither a file nor a shipped config ({', '.join(names)})")
    return path


def load_config(source) -> RunConfig:
    """A RunConfig from a RunConfig, a mapping, a YAML path or the name of a shipped config."""
    if isinstance(source, RunConfig):
        return source
    if isinstance(source, dict):
        return config.from_dict(RunConfig, source)
    path = Path(source)
    if not path.exists() and path.parent == Path("."):
        path = shipped_config(str(source))
    if not path.exists():
        raise MWMError(f"config {path} does not exist (see experiments/configs/ and mwmjax/configs/)")
    return config.load_yaml(RunConfig, path)


def dataset_spec(d: DataConfig) -> DatasetSpec:
    """The DatasetSpec a run's data section follows: d.dataset for a folder, the built-in world's for "sim"."""
    return load_dataset_spec(d.dataset if d.source == "nwm" else "sim")


def dataset(d: DataConfig, split: str | None = None, num_traj: int | None = None):
    """-> (TrajectoryDataset, DatasetSpec) of a run's data section: source "nwm" (a folder) or
    "sim" (the built-in world). num_traj (sim only): record this many trajectories of the split
    instead of the config's count (e.g. more held-out ones for an evaluation with the power to decide)."""
    split = split or d.split
    if d.source == "nwm":
        if not d.root:
            raise MWMError("data.source 'nwm' needs data.root: an NWM-format dataset folder (see `mwm data ingest`)")
        if num_traj is not None:
            raise MWMError("num_traj applies to the built-in world (data.source: sim), not to a dataset folder")
        spec = dataset_spec(d)
        return NWMFolderDataset(d.root, split, spec, image_size=d.image_size, on_bad=d.on_bad), spec
    from mwmjax.sim.synth import synth_arrays

    s = d.sim
    # test trajectories come from a different operator seed in the same world
    seed = s.seed + (0 if split == "train" else 10_000)
    if num_traj is not None and num_traj < 1:
        raise MWMError(f"num_traj must be >= 1, got {num_traj}")
    n = num_traj if num_traj is not None else (s.num_traj if split == "train" else max(4, s.num_traj // 4))
    frames, poses = synth_arrays(seed, n, s.traj_len, d.image_size, world_seed=s.world)
    return ArrayDataset(frames, poses, on_bad=d.on_bad), dataset_spec(d)
