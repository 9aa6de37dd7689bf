"""The registry of training stages: each one's config section, what `mwm train` and `mwm sweep`
say it trains, and its builder (mwmjax.train.builders: RunConfig -> mwmjax.train.stage.Stage).

The command line reads this table when it builds its parser, so it imports nothing heavy; a
builder's module is imported when a stage is built. Adding a stage is its module (its config
section, its update and its builder), an entry here and its section's field in
`mwmjax.train.config.RunConfig` (tests/test_config.py checks that the two name the same stages).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable


def _stage1(cfg):
    from mwmjax.train.builders import stage1_stage

    return stage1_stage(cfg)


def _acc(cfg):
    from mwmjax.train.builders import acc_stage

    return acc_stage(cfg)


def _vae(cfg):
    from mwmjax.train.builders import vae_stage

    return vae_stage(cfg)


@dataclasses.dataclass(frozen=True)
class Entry:
    """A stage in the registry."""

    section: str  # its section of the run config
    summary: str  # what `mwm train STAGE` trains
    build: Callable  # RunConfig -> Stage
    sweep: str | None = None  # what `mwm sweep STAGE` trains; None: not swept (its step traces no settings)


STAGES = {
    "stage1": Entry("train", "teacher-forced diffusion pretraining of the CDiT", _stage1, "Stage I runs"),
    "acc": Entry("acc", "ACC + ICSD post-training of LoRA adapters on a frozen base model", _acc,
                 "ACC + ICSD post-training runs"),
    "vae": Entry("vae", "an SD-VAE-architecture tokenizer (L1 + LPIPS + KL), written as a diffusers folder", _vae),
}
