"""FlowNet3D (Liu, Qi, Guibas, CVPR 2019), the point-based scene-flow network of the paper's
Table 1, in plain torch: the network (`model.py` over `pointnet2.py`), its input from two sweeps
(`inputs.py`), its checkpoints, its eval method and its training (`training.py`,
`bench/train_flownet3d.py`).

Knows tensors, sweeps and poses; eval imports it, it imports eval's loop only to read training
pairs.
"""

from workbench.flownet3d.checkpoint import (FLOWNET3D_FORMAT, default_flownet3d_path,
                                            is_flownet3d_checkpoint, load_flownet3d,
                                            save_flownet3d)
from workbench.flownet3d.method import FlowNet3DMethod
from workbench.flownet3d.model import FlowNet3D, FlowNet3DConfig, FlowNet3DOutput

__all__ = ["FLOWNET3D_FORMAT", "FlowNet3D", "FlowNet3DConfig", "FlowNet3DMethod",
           "FlowNet3DOutput", "default_flownet3d_path", "is_flownet3d_checkpoint",
           "load_flownet3d", "save_flownet3d"]
