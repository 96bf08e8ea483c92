"""Pseudo-labels: the training-free `rigid` method labels unlabelled logs for training.

`pseudo_label(srcs, out)` labels many logs resumably (a ledger, as `workbench batch` keeps);
`pseudo_label_log(log, out)` labels one into a sidecar MCAP in the pseudo form of
`readers.groundtruth`; `read_sidecar` reads a sidecar's metadata back (the trainer's entry).
"""

from workbench.pseudo.labeller import (PoseRefineError, PseudoLabelConfig, PseudoSummary,
                                       pseudo_label_log)
from workbench.pseudo.labels import LabelConfig, SweepLabels, sweep_labels

__all__ = ["LabelConfig", "PoseRefineError", "PseudoLabelConfig", "PseudoSummary",
           "SweepLabels", "pseudo_label_log", "sweep_labels"]
