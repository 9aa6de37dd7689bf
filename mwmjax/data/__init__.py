"""NWM-format data: dataset specs and folders, action maths, image transform, sample builders
and the batch iterator."""

from mwmjax.data.loader import BatchIterator
from mwmjax.data.nwm_format import (
    ArrayDataset,
    BadFrameError,
    DatasetSpec,
    NWMFolderDataset,
    TrajectoryDataset,
    load_dataset_spec,
)
from mwmjax.data.samples import AccSamples, FrameSamples, PlanningSamples, RolloutSamples, Stage1Samples

__all__ = [
    "AccSamples",
    "ArrayDataset",
    "BadFrameError",
    "BatchIterator",
    "DatasetSpec",
    "FrameSamples",
    "NWMFolderDataset",
    "PlanningSamples",
    "RolloutSamples",
    "Stage1Samples",
    "TrajectoryDataset",
    "load_dataset_spec",
]
