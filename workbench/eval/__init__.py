"""`workbench eval`: the paper's Table 1 metrics and today's scene-flow metrics, over any logs
with ground truth in the documented form (`readers.groundtruth`), for checkpoints and baselines.

    result, files = run_eval(["bench.mcap"], "out/", weights={"AMDNet-RNN": "rnn.safetensors"})
"""

from workbench.eval.baselines import (Baseline, EvalFrame, IcpConfig, IcpGlobal, IcpPointwise,
                                      Method, Oracle, PointGT, ZeroMotion, icp, make_baseline,
                                      oracle_velocity)
from workbench.eval.metrics import FlowStats, MetricsConfig, class_group, point_flow, region_mask
from workbench.eval.objects import ObjectMetricsConfig, ObjectStats, SweepObjects, TruthBox
from workbench.eval.report import results_json, results_markdown, run_eval, write_report
from workbench.eval.metrics import estimate_road
from workbench.eval.runner import (EvalConfig, EvalResult, ModelMethod, build_methods, evaluate,
                                   gt_from_boxes, simulate_benchmark)

__all__ = [
    "Baseline", "EvalConfig", "EvalFrame", "EvalResult", "FlowStats", "IcpConfig", "IcpGlobal",
    "IcpPointwise", "Method", "MetricsConfig", "ModelMethod", "Oracle", "PointGT", "ZeroMotion",
    "build_methods", "class_group", "estimate_road", "evaluate", "gt_from_boxes", "icp",
    "make_baseline", "ObjectMetricsConfig", "ObjectStats", "oracle_velocity", "SweepObjects",
    "TruthBox", "point_flow", "region_mask", "results_json",
    "results_markdown", "run_eval", "simulate_benchmark", "write_report",
]
