"""AMDNet's configuration: one frozen, flat dataclass that travels inside every checkpoint."""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field, fields, replace

from workbench.errors import ConfigError
from workbench.grid import GridConfig

__all__ = ["Variant", "ModelConfig", "Runtime"]


class Runtime(str, enum.Enum):
    """What runs the network's step: torch, or its exported graph on ONNX Runtime
    (`workbench.model.runtime`)."""

    TORCH = "torch"
    ONNXRUNTIME = "onnxruntime"


class Variant(enum.Enum):
    """The paper's Table 1 variants, as options of one model family."""

    RNN = "rnn"  # AMDNet-RNN: warp the hidden state by the ego motion, then the cell
    CONV3D = "3dconv"  # AMDNet-3Dconv: warp all T feature maps into the last frame, 3D conv over time
    PCT = "pct"  # AMDNet-3Dconv-PCT: move the raw clouds into the last frame before the VFE
    NO_ODO = "no-odo"  # AMDNet-RNN-no-odo: the RNN without the warp

    @property
    def is_recurrent(self) -> bool:
        return self in (Variant.RNN, Variant.NO_ODO)

    @property
    def uses_odometry(self) -> bool:
        return self is not Variant.NO_ODO


@dataclass(frozen=True)
class ModelConfig:
    """AMDNet hyper-parameters. Widths are channel counts; the lean defaults target a 2-core CPU.

    - `grid`: the cells and z layers the network is built for. The network is fully convolutional
      and takes the grid of each call, so the extent may differ (training crops), but `cell_m`,
      `z_min_m`, `z_max_m` and `z_cell_m` must match (the VFE stacks exactly `grid.Z` layers).
    - `point_features`: the input columns, in order; the first three are x, y, z (metres, sensor
      frame). `intensity` (if present) is divided by `intensity_scale` and clipped to [0, 1]:
      1.0 (default) for intensities already in [0, 1] (our simulator, KITTI reflectance); 255 for
      8-bit ROS / Argoverse intensities. The clip keeps an unexpected range from blowing up.
    - `vfe_channels`: all but the last entry are VFE layers (pointwise linear to half the width,
      concatenated with the voxel max); the last is the pointwise linear before the final max-pool.
    - `bev_channels`: width after the 1x1 squash of the (C*Z) column stack and the two 3x3 convs.
    - `hidden_channels`: the recurrent state H (RNN variants) or the 3D-conv output (3Dconv, PCT).
    - `backbone_width`: ResNet18 base width (the paper's ResNet18 uses 64; 32 is the lean default).
    - `fpn_channels`, `head_channels`: FPN and head widths.
    - `num_sweeps`: sweeps per sequence (the 3D conv's temporal kernel for 3Dconv / PCT).
    - `state_stride`: 1 (the paper's layout) runs the encoder's 3x3 convs, the recurrent cell and
      the backbone's input at the grid's cells; 2 makes the encoder's first 3x3 conv strided, so
      that the cell and the backbone run on cells twice the size (`state_grid`; the backbone
      then has no strided stem of its own) and the heads upsample back to the grid, with no
      full-resolution skip. About 4x fewer operations in the cell and the encoder; outputs stay
      on the grid's cells. RNN variants, grids of an even number of cells a side.
    - `seg_threshold`: probability above which a cell is dynamic (binarises the segmentation).
    """

    variant: Variant = Variant.RNN
    grid: GridConfig = field(default_factory=GridConfig)
    point_features: tuple[str, ...] = ("x", "y", "z", "intensity")
    intensity_scale: float = 1.0
    vfe_channels: tuple[int, ...] = (16, 16)
    bev_channels: int = 16
    hidden_channels: int = 16
    backbone_width: int = 32
    fpn_channels: int = 32
    head_channels: int = 16
    num_sweeps: int = 5
    seg_threshold: float = 0.5
    state_stride: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.variant, Variant):
            raise ConfigError(f"variant must be a Variant, got {self.variant!r}")
        if tuple(self.point_features[:3]) != ("x", "y", "z"):
            raise ConfigError(f"point_features must start with x, y, z, got {self.point_features}")
        if len(set(self.point_features)) != len(self.point_features):
            raise ConfigError(f"point_features has duplicates: {self.point_features}")
        if not self.intensity_scale > 0:
            raise ConfigError(f"intensity_scale must be > 0, got {self.intensity_scale}")
        if len(self.vfe_channels) < 1 or any(c < 2 or c % 2 for c in self.vfe_channels[:-1]):
            raise ConfigError(f"vfe_channels must be even widths (last may be odd), got {self.vfe_channels}")
        widths = (self.bev_channels, self.hidden_channels, self.backbone_width, self.fpn_channels,
                  self.head_channels, self.vfe_channels[-1])
        if any(int(w) < 1 for w in widths):
            raise ConfigError(f"channel widths must be >= 1, got {widths}")
        if self.num_sweeps < 1:
            raise ConfigError(f"num_sweeps must be >= 1, got {self.num_sweeps}")
        if not 0.0 < self.seg_threshold < 1.0:
            raise ConfigError(f"seg_threshold must be in (0, 1), got {self.seg_threshold}")
        if type(self.state_stride) is not int or self.state_stride not in (1, 2):
            raise ConfigError(f"state_stride must be 1 or 2, got {self.state_stride!r}")
        if self.state_stride == 2 and not self.variant.is_recurrent:
            raise ConfigError(f"state_stride 2 is for the recurrent variants, got {self.variant.value}")
        self.check_grid(self.grid)

    @property
    def num_point_features(self) -> int:
        return len(self.point_features)

    def state_grid(self, grid: GridConfig) -> GridConfig:
        """The grid of the recurrent state (and the warp) for outputs on `grid`: `grid` itself, or
        the same extent in cells `state_stride` times the size."""
        if self.state_stride == 1:
            return grid
        return replace(grid, cell_m=grid.cell_m * self.state_stride)

    def check_grid(self, grid: GridConfig) -> None:
        """Raise ConfigError unless `grid` has this config's cells and z layers (extent may differ)
        and, with `state_stride` 2, an even number of cells a side."""
        if self.state_stride > 1 and (grid.H % self.state_stride or grid.W % self.state_stride):
            raise ConfigError(f"state_stride {self.state_stride} needs a grid of a multiple of "
                              f"{self.state_stride} cells a side, got {grid.H} x {grid.W}")
        ref = self.grid
        same = (abs(grid.cell_m - ref.cell_m) < 1e-9 and abs(grid.z_min_m - ref.z_min_m) < 1e-9
                and abs(grid.z_max_m - ref.z_max_m) < 1e-9 and abs(grid.z_cell_m - ref.z_cell_m) < 1e-9)
        if not same:
            raise ConfigError(
                f"grid cells/layers must match the model's (cell {ref.cell_m} m, z {ref.z_min_m}.."
                f"{ref.z_max_m} m by {ref.z_cell_m} m), got cell {grid.cell_m} m, z {grid.z_min_m}.."
                f"{grid.z_max_m} m by {grid.z_cell_m} m")

    def to_dict(self) -> dict:
        """A JSON-ready dict (enums as their values, tuples as lists)."""
        d = asdict(self)
        d["variant"] = self.variant.value
        d["point_features"] = list(self.point_features)
        d["vfe_channels"] = list(self.vfe_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Inverse of `to_dict`; unknown keys raise ConfigError (a config from a newer version)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown ModelConfig keys {unknown}; expected a subset of {sorted(names)}")
        kw = dict(d)
        try:
            if "variant" in kw:
                kw["variant"] = Variant(kw["variant"])
            if "grid" in kw:
                kw["grid"] = GridConfig(**kw["grid"])
        except (ValueError, TypeError) as e:
            raise ConfigError(f"invalid ModelConfig: {e}") from e
        for key in ("point_features", "vfe_channels"):
            if key in kw:
                if isinstance(kw[key], (str, bytes)) or not hasattr(kw[key], "__iter__"):
                    raise ConfigError(f"{key} must be a list, got {kw[key]!r}")
                kw[key] = tuple(kw[key])
        try:
            return cls(**kw)
        except TypeError as e:  # a wrong type for a field, e.g. a number for a list
            raise ConfigError(f"invalid ModelConfig: {e}") from e
