"""AMDNet (Any Motion Detector): the network, its streaming API and its checkpoints.

Knows tensors and the grid (`workbench.grid`); nothing of MCAP, rerun or the CLI.
"""

from workbench.model.amdnet import AMDNet, AMDNetOutput, transform_points
from workbench.model.checkpoint import (
    average_checkpoints,
    checkpoint_sha256,
    default_weights_path,
    load_checkpoint,
    load_default_model,
    load_extra_tensors,
    save_checkpoint,
)
from workbench.model.config import ModelConfig, Variant
from workbench.model.egomotion import warp
from workbench.model.export import export_onnx
from workbench.model.runtime import Runtime
from workbench.model.stream import MotionStream, ResetReason, StepResult
from workbench.model.voxelize import Voxels, voxelize

__all__ = [
    "AMDNet",
    "AMDNetOutput",
    "ModelConfig",
    "MotionStream",
    "ResetReason",
    "Runtime",
    "StepResult",
    "Variant",
    "Voxels",
    "average_checkpoints",
    "checkpoint_sha256",
    "default_weights_path",
    "export_onnx",
    "load_checkpoint",
    "load_default_model",
    "load_extra_tensors",
    "save_checkpoint",
    "transform_points",
    "voxelize",
    "warp",
]
