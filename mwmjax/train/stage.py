"""What a training stage is to the driver (`mwmjax.train.loop`), and the settings its step traces.

A stage is one pure update, `update(state, batch, key, shared, setup, hypers) -> (state,
metrics)`, with the data it reads, its initial state and what it writes at the end (`Stage`).
The driver compiles the update for one run or vmaps it over K stacked runs (a sweep group,
`mwmjax.train.sweep`); a run of `mwm train` is a group of one.

`Hypers` are the float settings the update reads as traced values, so one compiled step serves
any of their values: () float32 each, (K,) stacked in a sweep. A config section builds its own
(`Stage1Config.hypers()`, `ACCConfig.hypers()`); a field a stage does not trace stays None.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import numpy as np


def _f32(v) -> np.float32:
    return np.float32(np.inf if v is None else v)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Hypers:
    """Traced settings of a step. clip_norm is read only when the section's clip_norm is set
    (None, no clipping, is a program choice, given here as inf). `PATHS`: each field's key in
    its config section (lora_scale is α/r; r, a shape, stays static)."""

    lr: Any
    weight_decay: Any
    clip_norm: Any
    ema_decay: Any = None  # Stage I
    lora_scale: Any = None  # ACC

    PATHS: ClassVar[dict[str, str]] = {"lr": "lr", "weight_decay": "weight_decay", "clip_norm": "clip_norm",
                                       "ema_decay": "ema_decay", "lora_scale": "lora.alpha"}

    @staticmethod
    def of(section, **extra) -> Hypers:
        """The optimiser settings of a config section (lr, weight_decay, clip_norm), plus `extra` fields."""
        return Hypers(_f32(section.lr), _f32(section.weight_decay), _f32(section.clip_norm),
                      **{k: _f32(v) for k, v in extra.items()})

    def paths(self) -> list[str]:
        """The section-relative config keys of the settings traced here."""
        return [p for name, p in self.PATHS.items() if getattr(self, name) is not None]


def identity(batch: dict) -> dict:
    """A host batch as it is: the `prepare` of a stage whose update takes the batch the iterator builds."""
    return batch


@dataclasses.dataclass(frozen=True)
class Stage:
    """A stage of a run config, ready to train. Everything here is shared by the runs of a sweep
    group; what differs per run (seed, traced settings) comes from each run's config section."""

    name: str  # "stage1" | "acc" | "vae": the checkpoint's tag and the progress bar's label
    dataset: Any
    builder: Any  # a sample builder (mwmjax.data.samples)
    batch_size: int
    total: int  # run until this many steps in all
    update: Callable  # (state, batch, key, shared, setup, hypers) -> (state, metrics)
    setup: Any  # the static configs the compiled update is specialised on
    shared: Any  # what the update reads and never changes (frozen parameters)
    fresh: Callable  # base key -> the initial state
    grid: Callable  # (state, host batch, step) -> image rows for samples/step_XXXXXX.png
    finish: Callable  # (section, config record, host state, run_dir, step) -> outputs ({"model": path, ...})
    caption: str = ""  # what the sample grid's columns are, under its title
    prepare: Callable = identity  # host batch -> the batch `update` takes
    world_model: Callable | None = None  # state -> WorldModel, for the evaluation hook
    devices: int = 1  # data-parallel devices of each process (0: all)
    fsdp: bool = False  # also shard the state's large leaves over the devices

    def capped(self, max_steps: int | None) -> Stage:
        """The stage stopped after `max_steps` steps in all (None: its own count)."""
        return self if max_steps is None else dataclasses.replace(self, total=min(self.total, max_steps))
