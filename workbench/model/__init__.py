"""AMDNet (Any Motion Detector): the network, its streaming API and its checkpoints.

Knows tensors and the grid (`workbench.grid`); nothing of MCAP, rerun or the CLI.
"""

from typing import TYPE_CHECKING

from workbench import lazy_exports

if TYPE_CHECKING:
    from workbench.model.amdnet import AMDNet, AMDNetOutput, transform_points
    from workbench.model.checkpoint import (
        SHIPPED_WEIGHTS,
        average_checkpoints,
        checkpoint_sha256,
        default_weights_path,
        load_checkpoint,
        load_default_model,
        load_extra_tensors,
        save_checkpoint,
        weights_path,
    )
    from workbench.model.config import ModelConfig, Runtime, Variant
    from workbench.model.egomotion import warp
    from workbench.model.export import export_onnx
    from workbench.model.step import ResetReason, StepResult
    from workbench.model.stream import MotionStream
    from workbench.model.voxelize import Voxels, voxelize

__all__ = [
    "AMDNet",
    "AMDNetOutput",
    "ModelConfig",
    "MotionStream",
    "ResetReason",
    "SHIPPED_WEIGHTS",
    "Runtime",
    "StepResult",
    "Variant",
    "Voxels",
    "average_checkpoints",
    "checkpoint_sha256",
    "default_weights_path",
    "export_onnx",
    "export_torchscript",
    "load_checkpoint",
    "load_default_model",
    "load_extra_tensors",
    "save_checkpoint",
    "transform_points",
    "voxelize",
    "warp",
    "weights_path",
]
__getattr__ = lazy_exports(__name__, {
    **dict.fromkeys(["AMDNet", "AMDNetOutput", "transform_points"], "amdnet"),
    **dict.fromkeys(["SHIPPED_WEIGHTS", "average_checkpoints", "checkpoint_sha256",
                     "default_weights_path", "load_checkpoint", "load_default_model",
                     "load_extra_tensors", "save_checkpoint", "weights_path"], "checkpoint"),
    **dict.fromkeys(["ModelConfig", "Runtime", "Variant"], "config"),
    "warp": "egomotion",
    "export_onnx": "export",
    "export_torchscript": "traced",
    "MotionStream": "stream",
    **dict.fromkeys(["ResetReason", "StepResult"], "step"),
    **dict.fromkeys(["Voxels", "voxelize"], "voxelize"),
})
