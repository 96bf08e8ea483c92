"""AMDNet training: cached logs -> augmented T-sweep sequences on random crops -> Adam.

`train(TrainConfig(...), logs, out_dir)` is the whole public surface for users; the pieces
(`cache_log`, `augment_sequence`, `make_batch`) are exported for tests and tools.
"""

from workbench.train.augment import SequenceSample, augment_sequence, similarity
from workbench.train.batch import Batch, choose_crop, make_batch
from workbench.train.dataset import (CacheSpec, LabelSet, LabelSource, LogCache, TrainingSet,
                                     cache_log)
from workbench.train.loop import TrainConfig, TrainResult, train

__all__ = [
    "Batch",
    "CacheSpec",
    "LabelSet",
    "LabelSource",
    "LogCache",
    "SequenceSample",
    "TrainConfig",
    "TrainResult",
    "TrainingSet",
    "augment_sequence",
    "cache_log",
    "choose_crop",
    "make_batch",
    "similarity",
    "train",
]
