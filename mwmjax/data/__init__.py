"""NWM-format data: dataset folders, action maths, image transform, sample builders
and the batch iterator."""

from mwmjax.data.loader import BatchIterator
from mwmjax.data.nwm_format import (
    ArrayDataset,
    BadFrameError,
    NWMFolderDataset,
    TrajectoryDataset,
)
from mwmjax.data.samples import AccSamples, FrameSamples, PlanningSamples, RolloutSamples, Stage1Samples

__all__ = [
    "AccSamples",
    "ArrayDataset",
    "BadFrameError",
    "BatchIterator",
    "FrameSamples",
    "NWMFolderDataset",
    "PlanningSamples",
    "RolloutSamples",
    "Stage1Samples",
    "TrajectoryDataset",
]
