"""The `workbench` command line. Turns flags into configs and calls library functions; no logic.

Each command imports its library lazily, so `workbench --help` stays fast. `main` (the
console script) also gives the process its CLI manners: SIGTERM cleans up as Ctrl-C does,
warnings and usage errors are one line each.
"""

from __future__ import annotations

import signal
import sys
import warnings
from pathlib import Path
from typing import Optional

import typer

from workbench import __version__
from workbench.errors import ConfigError, OutputExistsError, WorkbenchError

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode="markdown")
import_app = typer.Typer(no_args_is_help=True, help="Convert datasets into MCAP logs.\n\n"
                         "Example: `workbench import kitti ~/data/kitti-odometry -s 00 -o kitti00.mcap`")
app.add_typer(import_app, name="import")


def _flags_take_no_value() -> None:
    """typer's rich help prints a type after every option, flags included (`--force <bool>`), as
    if they took a value; its plain help leaves flags bare, and so does ours."""
    option = typer.core.TyperOption
    display_type = getattr(option, "display_type_rich", None)
    if display_type is None or getattr(display_type, "_flags_bare", False):
        return

    def bare_flags(self, ctx):
        return None if self.is_flag else display_type(self, ctx)

    bare_flags._flags_bare = True
    option.display_type_rich = bare_flags


_flags_take_no_value()


def _fail(err: Exception) -> None:
    typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _sweeps_points(s) -> str:
    """An import's size: its sweeps, their points, and the time from the first to the last."""
    span = f" over {s.duration_s:.2f} s" if s.sweeps > 1 else ""
    return f"{_plural(s.sweeps, 'sweep')}, {_plural(s.points, 'point')}{span}"


_WEIGHTS_HELP = ("Checkpoint, or a shipped network: default (the accurate one, used when this is "
                 "not given) or fast (about twice as fast a sweep; docs/RESULTS.md).")
_RUNTIME_HELP = ("The network's engine: torch, or onnxruntime (the exported graph; needs the onnx "
                 "extra, pip install 'motion-workbench[onnx]').")


def _runtime(value: str):
    from workbench.model.config import Runtime

    try:
        return Runtime(value)
    except ValueError:
        raise typer.BadParameter(f"--runtime must be torch or onnxruntime, got {value!r}")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_print_version,
                                       is_eager=True, expose_value=False,
                                       help="Print the version and exit.")):
    """AMDNet motion detection over MCAP LiDAR logs.

    Examples:

    ```
    workbench simulate --preset demo -o demo.mcap
    workbench annotate demo.mcap --rrd demo.rrd && workbench view demo.rrd
    ```
    """


# Commands are added below, one function each.


@app.command("info")
def info_cmd(
    path: Path = typer.Argument(..., help="An MCAP log."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    quick: bool = typer.Option(False, "--quick",
                               help="Structure only: skip the full read (CRCs, time order)."),
    sample: int = typer.Option(10, "--sample", min=1, help="Sweeps sampled per LiDAR topic."),
):
    """Channels, schemas, counts, duration, LiDAR/pose sources and health of a log.

    Exits 0 whatever the log's health (it is reported); 2 when PATH is not an MCAP log.

    Examples:

    ```
    workbench info drive.mcap
    workbench info drive.mcap --quick --json
    ```
    """
    import json

    from workbench.info import info_to_json, log_info, render

    info = log_info(path, sample_sweeps=sample, full_check=not quick)
    if as_json:
        typer.echo(json.dumps(info_to_json(info), indent=2))
    else:
        render(info)


@app.command("annotate")
def annotate_cmd(
    log: Path = typer.Argument(..., help="The input MCAP log (never modified)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Output (default LOG.motion.mcap)."),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="Also write a rerun recording."),
    weights: Optional[Path] = typer.Option(None, "--weights", help=_WEIGHTS_HELP),
    lidar_topic: Optional[str] = typer.Option(None, "--lidar-topic", help="LiDAR topic (auto)."),
    pose_source: Optional[str] = typer.Option(None, "--pose-source", help="'tf' or a pose topic (auto)."),
    start: Optional[float] = typer.Option(None, "--start", help="Seconds after the log start."),
    end: Optional[float] = typer.Option(None, "--end", help="Seconds after the log start."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
    runtime: str = typer.Option("torch", "--runtime", help=_RUNTIME_HELP),
    onnx_graph: Optional[Path] = typer.Option(
        None, "--onnx-graph", help="With --runtime onnxruntime: run this graph of the weights' step "
                                   "(e.g. `workbench export --int8`) instead of their fp32 export."),
    encoding: str = typer.Option("foxglove", "--encoding", help="foxglove | ros2 (new channels)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="torch threads (default: all cores but 1-3, e.g. 1 of 2, 6 of 8)."),
    no_ego_motion: bool = typer.Option(False, "--no-ego-motion",
                                       help="Annotate a log without poses (identity warps)."),
    no_untwist: bool = typer.Option(False, "--no-untwist", help="Do not de-skew sweeps."),
    method: str = typer.Option(
        "hybrid", "--method",
        help="hybrid (the network proposes, a rigid-motion check of each cluster against the "
             "previous sweep disposes), amdnet (the network alone) or rigid (the check alone, "
             "no network)."),
    ego_motion: str = typer.Option(
        "refine", "--ego-motion",
        help="refine (register each sweep to the previous one from the logged motion), logged "
             "(the log's poses as they are) or lidar (LiDAR-only odometry; also used, with a "
             "warning, for a log without any pose source)."),
    compression: str = typer.Option(
        "input", "--compression",
        help="Output chunks: input (the input's: its chunks are copied whole), none, lz4 or "
             "zstd (a compression other than the input's rewrites every message into new "
             "chunks, large messages apart from small ones)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    json_summary: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
):
    """Write LOG.motion.mcap: every input record plus velocity grids, objects and tracks.

    Exit code 0 when the whole log was read, 3 when it was damaged (annotated as far as it
    could be read; the summary says what was lost), 2 on an error.

    Examples:

    ```
    workbench annotate drive.mcap --rrd drive.rrd
    workbench annotate drive.mcap -o part.motion.mcap --start 10 --end 40
    ```
    """
    from workbench.annotate import AnnotateConfig, annotate_log, default_torch_threads
    from workbench.annotate.outputs import Encoding
    from workbench.annotate.progress import annotate_progress, print_annotate_summary

    from readers.writer import Compression

    try:
        enc = Encoding(encoding)
    except ValueError:
        raise typer.BadParameter(f"--encoding must be foxglove or ros2, got {encoding!r}")
    choices = {"input": None, "none": Compression.NONE, "lz4": Compression.LZ4,
               "zstd": Compression.ZSTD}
    if compression not in choices:
        raise typer.BadParameter(f"--compression must be one of {', '.join(choices)}, got "
                                 f"{compression!r}")
    from workbench.methods import Method
    from workbench.odometry import EgoMotionConfig, PoseMode

    try:
        chosen, pose_mode = Method(method), PoseMode(ego_motion)
    except ValueError:
        raise typer.BadParameter(f"--method must be hybrid, amdnet or rigid and --ego-motion "
                                 f"refine, logged or lidar, got {method!r} and {ego_motion!r}")
    config = AnnotateConfig(lidar_topic=lidar_topic, pose_source=pose_source, start_s=start,
                            end_s=end, untwist=not no_untwist, no_ego_motion=no_ego_motion,
                            encoding=enc, device=device, compression=choices[compression],
                            torch_threads=threads or default_torch_threads(),
                            method=chosen, ego_motion=EgoMotionConfig(mode=pose_mode),
                            runtime=_runtime(runtime), onnx_graph=onnx_graph)
    with annotate_progress(enabled=not quiet and not json_summary) as progress:
        summary = annotate_log(log, out, config=config, weights=weights, overwrite=force,
                               rrd_path=rrd, progress=progress)
    if json_summary:
        typer.echo(summary.to_json())
    else:
        print_annotate_summary(summary)
    if not summary.health_ok:
        raise typer.Exit(code=3)


@app.command("view")
def view_cmd(
    path: Path = typer.Argument(..., help="A .rrd recording or an annotated .motion.mcap."),
    web: bool = typer.Option(False, "--web", help="Serve rerun's web viewer instead."),
    bind: str = typer.Option("127.0.0.1", "--bind", help="Interface the viewer's servers bind."),
    port: Optional[int] = typer.Option(None, "--port", help="gRPC port (default: 9876 for --web, "
                                       "a free one otherwise)."),
    web_port: Optional[int] = typer.Option(None, "--web-port", help="Web viewer HTTP port (9090)."),
    screenshot: Optional[Path] = typer.Option(None, "--screenshot",
                                              help="Render headless and save this PNG."),
    every: int = typer.Option(1, "--every", help="Log every K-th frame (.mcap input)."),
    first_frame: int = typer.Option(0, "--first-frame", help="First frame index (.mcap input)."),
    last_frame: Optional[int] = typer.Option(None, "--last-frame",
                                             help="Last frame index, inclusive."),
    start: Optional[int] = typer.Option(None, "--start", hidden=True, help="Old --first-frame."),
    end: Optional[int] = typer.Option(None, "--end", hidden=True, help="Old --last-frame."),
    point_every: int = typer.Option(1, "--point-every", help="Keep every K-th point."),
    max_points: int = typer.Option(0, "--max-points", help="At most N points per frame (0: all)."),
    max_speed: float = typer.Option(10.0, "--max-speed", help="Speed of full HSV saturation, m/s."),
    window_size: str = typer.Option("1600x900", "--window-size", help="Screenshot size WxH."),
    frame: Optional[int] = typer.Option(None, "--frame", help="The frame a --screenshot shows "
                                        "(default: the one with the most moving objects)."),
):
    """Open a recording (or render an annotated log) in rerun; --web serves it, --screenshot saves a PNG.

    Examples:

    ```
    workbench view drive.rrd
    workbench view drive.motion.mcap --first-frame 100 --last-frame 200 --web
    ```
    """
    from viz.recorder import VizConfig
    from viz.view import view

    # Frame indices, named apart from annotate's --start/--end, which are seconds.
    first_frame = first_frame if start is None else start
    last_frame = last_frame if end is None else end
    config = VizConfig(max_speed_mps=max_speed, frame_start=first_frame, frame_end=last_frame,
                       frame_every=every, point_every=point_every, max_points=max_points)
    out = view(path, web=web, bind=bind, port=port, web_port=web_port, screenshot_to=screenshot,
               frame=frame, config=config, window_size=window_size)
    if out is not None:
        typer.echo(f"wrote {out}")


@app.command("train")
def train_cmd(
    logs: list[Path] = typer.Argument(..., help="Training MCAP logs (with a /gt boxes "
                                                "channel), or pseudo-label sidecars."),
    out: Path = typer.Option(..., "-o", "--out", help="Run folder: checkpoints, loss log, cache."),
    labels: str = typer.Option(
        "gt", "--labels",
        help="gt (labelled logs), pseudo (sidecars of `workbench pseudo-label`: the logs they "
             "name, with their pseudo-labels, each box weighted by its confidence) or mixed "
             "(both; windows drawn uniformly over all)."),
    steps: int = typer.Option(400_000, "--steps", help="Total optimiser steps (across resumes)."),
    batch: int = typer.Option(4, "--batch", help="Sequences per batch."),
    sweeps: int = typer.Option(5, "--sweeps", help="Sweeps per sequence."),
    crop_m: float = typer.Option(32.0, "--crop-m", help="Side of the random square BEV crop, m."),
    lr: float = typer.Option(3e-4, "--lr", help="Adam learning rate."),
    lr_step: int = typer.Option(70_000, "--lr-step", help="Steps between learning-rate drops."),
    lr_gamma: float = typer.Option(0.5, "--lr-gamma", help="Learning-rate factor at each drop."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    label_source: str = typer.Option("gt", "--label-source",
                                     help="gt (/gt/boxes) or detections (/gt/detections + tracker)."),
    checkpoint_every: int = typer.Option(1000, "--checkpoint-every", help="Steps between checkpoints."),
    seed: int = typer.Option(0, "--seed", help="Seed of sampling and initialisation."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Log cache (default OUT/cache)."),
    intensity_scale: Optional[float] = typer.Option(
        None, "--intensity-scale",
        help="Raw intensity divided by this is the model input (default: ModelConfig's; 1 suits "
             "[0, 1] reflectance as the simulator writes, 255 8-bit). A resumed run keeps its value."),
    loss_sweeps: int = typer.Option(
        1, "--loss-sweeps",
        help="The loss covers the last K sweeps of each sequence, each against its own labels "
             "(1: the last only; sweeps - 1: every sweep with a history). Recurrent variants."),
    init: Optional[Path] = typer.Option(
        None, "--init", help="Start a new run from this checkpoint (fine-tuning); its config wins."),
    stretch_prob: float = typer.Option(
        0.0, "--stretch-prob", help="Chance that each moving labelled vehicle of a sequence is "
                                    "made truck- or bus-sized (long-vehicle augmentation; 0: off)."),
    background_velocity_weight: float = typer.Option(
        0.0, "--background-velocity-weight",
        help="Weight of a velocity loss towards 0 on the static world's cells (0: the paper's "
             "loss, velocity only inside label boxes)."),
    label_classes: str = typer.Option(
        "car,pedestrian", "--label-classes",
        help="Comma-separated box classes that are labels (others are unlabelled: ignored when "
             "they move, static otherwise). Add parked_car for the simulator's parked cars."),
    teacher: Optional[Path] = typer.Option(
        None, "--teacher", help="Distil from this checkpoint (or a shipped network): its grids are "
                                "a second target on every cell; a new run's network is the "
                                "teacher's but for --set (give it again with --resume)."),
    distill_weight: float = typer.Option(
        1.0, "--distill-weight", help="With --teacher: weight of the distillation loss."),
    model_set: list[str] = typer.Option(
        [], "--set", metavar="FIELD=VALUE",
        help="A new run's network: a ModelConfig field, e.g. --set state_stride=2 (repeatable; "
             "JSON values); the others are the defaults, or the --teacher's."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Train AMDNet (lean AMDNet-RNN config) on MCAP logs; resumable, writes a loss log.

    Examples:

    ```
    workbench train logs/*.mcap -o runs/a --steps 20000
    workbench train logs/*.mcap -o runs/a --steps 40000 --resume
    workbench train pseudo/*.pseudo.mcap --labels pseudo --init shipped.safetensors -o runs/p
    workbench train logs/*.mcap -o runs/fast --set state_stride=2 --set backbone_width=16 \
        --set fpn_channels=16 --teacher shipped.safetensors --loss-sweeps 4
    ```
    """
    import json

    from workbench.model import ModelConfig
    from workbench.sim.config import parse_enum
    from workbench.train import LabelSet, LabelSource, TrainConfig, train

    config = TrainConfig(
        steps=steps, batch_size=batch, num_sweeps=sweeps, crop_m=crop_m, lr=lr,
        lr_step_steps=lr_step, lr_gamma=lr_gamma, device=device, seed=seed,
        label_source=parse_enum(LabelSource, label_source, "label source"),
        labels=parse_enum(LabelSet, labels, "labels"),
        checkpoint_every_steps=checkpoint_every,
        cache_dir=None if cache_dir is None else str(cache_dir), loss_sweeps=loss_sweeps,
        stretch_prob=stretch_prob, background_velocity_weight=background_velocity_weight,
        label_classes=tuple(c.strip() for c in label_classes.split(",")),
        distill_weight=distill_weight if teacher is not None else 0.0,
    )
    overrides = {}
    for item in model_set:
        field_name, sep, value = item.partition("=")
        if not sep:
            raise typer.BadParameter(f"--set takes FIELD=VALUE, got {item!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value  # a bare string, e.g. --set variant=rnn
        overrides[field_name.strip()] = tuple(parsed) if isinstance(parsed, list) else parsed
    if intensity_scale is not None:
        overrides["intensity_scale"] = intensity_scale
    from workbench.model import weights_path

    if init is not None:
        model_config = None  # the checkpoint's
        if overrides:
            raise typer.BadParameter("--set and --intensity-scale come from the --init checkpoint")
    else:
        from workbench.train.distill import student_config

        try:  # a student is its teacher's network but for --set
            model_config = student_config(None if teacher is None else weights_path(teacher),
                                          overrides)
        except ConfigError as e:
            raise typer.BadParameter(str(e), param_hint="--set") from e

    r = train(config, logs, out, model_config=model_config, resume=resume, progress=not quiet,
              init_weights=None if init is None else weights_path(init),
              teacher_weights=None if teacher is None else weights_path(teacher))
    typer.echo(f"trained to step {r.steps} ({r.seconds_per_step:.2f} s/step); last loss "
               f"{r.last_loss:.4f}; model {r.final_checkpoint}; loss log {r.loss_log}")


@app.command("pseudo-label")
def pseudo_label_cmd(
    srcs: list[str] = typer.Argument(..., help="Unlabelled logs: files, folders (recursive "
                                               "*.mcap), globs or URI list files."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for the pseudo-label sidecars "
                                                      "(STEM.KEY.pseudo.mcap) and the ledger."),
    max_range: float = typer.Option(40.0, "--max-range", help="Points farther than this (m) "
                                                              "are marked ignore."),
    workers: int = typer.Option(1, "--workers", min=1, help="Logs labelled at once (processes)."),
    lidar_topic: Optional[str] = typer.Option(None, "--lidar-topic", help="LiDAR topic (auto)."),
    retry_failed: bool = typer.Option(False, "--retry-failed",
                                      help="Run failed and quarantined logs again."),
    force: bool = typer.Option(False, "--force", help="Redo logs that are already done."),
    json_report: bool = typer.Option(False, "--json", help="Print the report as JSON."),
):
    """Pseudo-label unlabelled logs with the rigid method (refined ego motion), resumably.

    Each log gets a sidecar MCAP of pseudo ground truth (/pseudo/points, /pseudo/boxes,
    /pseudo/ego; see readers/groundtruth.py) that `workbench train --labels pseudo|mixed`
    reads. A re-run skips the logs already done. Exit code 0 when every log is done, 3 when
    some failed (each named with its error), 2 on an error.

    Examples:

    ```
    workbench pseudo-label fleet/*.mcap --out pseudo/
    workbench train pseudo/*.pseudo.mcap --labels pseudo --init shipped.safetensors -o runs/p
    ```
    """
    import dataclasses

    from workbench.pseudo import LabelConfig, PseudoLabelConfig
    from workbench.pseudo.run import pseudo_label

    config = PseudoLabelConfig(labels=dataclasses.replace(LabelConfig(), max_range_m=max_range),
                               lidar_topic=lidar_topic)

    def show(row: dict) -> None:
        name = Path(row["input"]).name
        if json_report:
            return
        if row["status"] == "done":
            how = f"{row['sweeps']} sweeps in {row['seconds']:.1f} s" if row["action"] == "ran" \
                else f"{row['action']}: done before"
            typer.echo(f"{name}: {how} -> {Path(row['output']).name}")
        elif row["action"] == "ran":
            last = row["error"].strip().splitlines()[-1] if row["error"] else ""
            typer.secho(f"{name}: {row['status']}: {last}", fg=typer.colors.RED, err=True)
        else:
            typer.secho(f"{name}: {row['status']} before (--retry-failed runs it again)",
                        fg=typer.colors.RED, err=True)

    report = pseudo_label(srcs, out, config, workers=workers, force=force,
                          retry_failed=retry_failed, on_job=show)
    if json_report:
        typer.echo(report.to_json())
    else:
        done = report.count("status", "done")
        typer.echo(f"{done} of {len(report.jobs)} logs pseudo-labelled in {out} "
                   f"({report.count('action', 'ran')} run now, {report.seconds:.1f} s)")
        for u in report.unreadable:
            typer.secho(f"unreadable: {u['error']}", fg=typer.colors.RED, err=True)
    if not report.ok:
        raise typer.Exit(code=3)


@app.command("average-weights")
def average_weights_cmd(
    checkpoints: list[Path] = typer.Argument(..., help="Two or more checkpoints of one network "
                                                       "(for example a run's last few)."),
    out: Path = typer.Option(..., "-o", "--out", help="Output .safetensors."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
):
    """Average the weights of several checkpoints of one run into one checkpoint.

    Examples:

    ```
    workbench average-weights runs/a/checkpoints/step_000390*.safetensors -o avg.safetensors
    ```
    """
    from workbench.model import average_checkpoints

    path = average_checkpoints(checkpoints, out, overwrite=force)
    typer.echo(f"wrote {path} (mean of {len(checkpoints)} checkpoints)")


@app.command("export")
def export_cmd(
    weights: Optional[Path] = typer.Argument(None, help=_WEIGHTS_HELP),
    fmt: str = typer.Option("onnx", "--format", help="onnx, or torchscript (LibTorch)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Output (default WEIGHTS.onnx "
                                                                 "or .pt, or amdnet_rnn.onnx "
                                                                 "or .pt here)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
    int8: bool = typer.Option(False, "--int8", help="The backbone's convolutions in int8, "
                                                    "calibrated on --calibration (docs/export.md)."),
    calibration: Optional[Path] = typer.Option(
        None, "--calibration", help="With --int8: a log whose first sweeps calibrate the "
                                    "activations (default: a simulated benchmark-preset log)."),
    calibration_sweeps: int = typer.Option(24, "--calibration-sweeps", min=2,
                                           help="With --int8: sweeps of the calibration log."),
):
    """Export the network's streaming step as one ONNX graph, or as a TorchScript archive
    (docs/export.md).

    ONNX: inputs the voxelised sweep, the previous hidden state and the 4x4 ego motion between
    the two sweeps; outputs the new hidden state, velocity and segmentation. Needs the onnx
    extra (`pip install 'motion-workbench[onnx]'`). TorchScript (`--format torchscript`, for
    LibTorch): the voxeliser too, and the step the torch runtime runs, bit for bit.

    Examples:

    ```
    workbench export --format onnx -o amdnet.onnx
    workbench export runs/a/final.safetensors
    workbench export fast --format torchscript -o amdnet_fast.pt
    workbench export --int8 -o amdnet_int8.onnx
    workbench annotate LOG --runtime onnxruntime --onnx-graph amdnet_int8.onnx
    ```
    """
    if fmt not in ("onnx", "torchscript"):
        raise typer.BadParameter(f"--format must be onnx or torchscript, got {fmt!r}")
    if (int8 or calibration is not None) and fmt != "onnx":
        raise typer.BadParameter("--int8 and --calibration write an ONNX graph; drop "
                                 "--format torchscript")
    if calibration is not None and not int8:
        raise typer.BadParameter("--calibration calibrates an --int8 export; add --int8")
    from workbench.model import checkpoint_sha256, export_onnx, load_checkpoint, weights_path

    path = weights_path(weights)
    suffix = ".onnx" if fmt == "onnx" else ".pt"
    if out is None:  # beside the user's checkpoint; a shipped network's goes here
        out = path.with_suffix(suffix) if path == weights else Path(path.stem + suffix)
    if out.resolve() == path.resolve():
        raise typer.BadParameter(f"the output {out} is the checkpoint itself; pass -o")
    model, _ = load_checkpoint(path)
    c = model.config
    if fmt == "torchscript":
        from workbench.model import export_torchscript

        written = export_torchscript(model, out, force=force,
                                     metadata={"checkpoint": path.name,
                                               "checkpoint_sha256": checkpoint_sha256(path)})
        typer.echo(f"wrote {written} ({written.stat().st_size / 1e6:.1f} MB, {c.variant.value}, "
                   f"grid {c.grid.H}x{c.grid.W}, TorchScript)")
        return
    if int8:
        written = _export_int8(model, out, calibration, calibration_sweeps, force)
        typer.echo(f"wrote {written} ({written.stat().st_size / 1e6:.1f} MB, {c.variant.value}, "
                   f"grid {c.grid.H}x{c.grid.W}, backbone int8)")
        return
    written = export_onnx(model, out, force=force,
                          metadata={"checkpoint": path.name,
                                    "checkpoint_sha256": checkpoint_sha256(path)})
    typer.echo(f"wrote {written} ({written.stat().st_size / 1e6:.1f} MB, {c.variant.value}, "
               f"grid {c.grid.H}x{c.grid.W})")


def _export_int8(model, out: Path, calibration: Optional[Path], sweeps: int, force: bool) -> Path:
    """`workbench.model.quantize.quantize_step`, calibrated on `calibration` or, without one, on a
    simulated benchmark-preset log (seed 5: neither a benchmark nor a validation seed)."""
    import tempfile

    from workbench.model.quantize import quantize_step

    if out.exists() and not force:
        raise OutputExistsError(f"{out} exists; pass --force to replace it")
    if calibration is not None:
        return quantize_step(model, out, calibration, sweeps=sweeps, force=force)
    from workbench.sim import preset_config, simulate_log

    with tempfile.TemporaryDirectory(prefix="workbench-calibration-") as work:
        log = Path(work) / "calibration.mcap"
        seconds = 0.1 * sweeps + 0.3
        simulate_log(preset_config("benchmark", seed=5, duration_s=seconds), log)
        return quantize_step(model, out, log, sweeps=sweeps, force=force)


@app.command("simulate")
def simulate_cmd(
    out: Path = typer.Option(..., "-o", "--out", help="Output .mcap."),
    preset: str = typer.Option("demo", "--preset", help="demo | train | benchmark | hard."),
    seed: int = typer.Option(0, "--seed", help="World/traffic seed (benchmark seeds are held out)."),
    duration_s: Optional[float] = typer.Option(None, "--duration-s", help="Log length (s)."),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="hdl64 | vlp32c | os128."),
    encoding: str = typer.Option("ros2", "--encoding", help="ros2 | foxglove."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
):
    """Simulate a labelled LiDAR log (ground truth on /gt/points, /gt/boxes, /gt/detections).

    Examples:

    ```
    workbench simulate --preset demo -o demo.mcap
    workbench simulate --preset train --seed 3 --duration-s 60 -o train3.mcap
    ```
    """
    from workbench.sim import preset_config, simulate_log
    from workbench.sim.config import Encoding, parse_enum

    cfg = preset_config(preset, seed=seed, duration_s=duration_s, sensor=sensor,
                        encoding=parse_enum(Encoding, encoding, "encoding"))
    s = simulate_log(cfg, out, overwrite=force)
    typer.echo(f"wrote {s.path}: {s.sweeps} sweeps, {s.points} points, {s.movers} movers, "
               f"{s.duration_s:.1f} s simulated in {s.elapsed_s:.1f} s")


@app.command("eval")
def eval_cmd(
    logs: Optional[list[Path]] = typer.Argument(None, help="MCAP logs with ground truth "
                                                "(/gt/points or /gt/boxes)."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for results.md, results.json and plots."),
    preset: Optional[str] = typer.Option(None, "--preset", help="benchmark: also evaluate on "
                                         "the simulator's held-out benchmark preset (--sim-logs "
                                         "logs, seeds 0..N-1, simulated into OUT/logs once and "
                                         "reused)."),
    sim_logs: int = typer.Option(3, "--sim-logs", min=1, help="Logs of --preset benchmark."),
    simulate_benchmark: int = typer.Option(0, "--simulate-benchmark", hidden=True,
                                           help="Old spelling of --preset benchmark --sim-logs N."),
    sim_duration: Optional[float] = typer.Option(None, "--sim-duration",
                                                 help="Seconds per simulated log (preset: 20)."),
    weights: list[str] = typer.Option([], "--weights", help="NAME=PATH of an AMDNet or FlowNet3D "
                                      "checkpoint (PATH may be a shipped network: default, fast); "
                                      "repeat for variants (default: the shipped AMDNet weights, "
                                      "if installed)."),
    baselines: str = typer.Option("zero,icp-global,icp-pointwise,oracle,rigid,flownet3d",
                                  "--baselines", help="Comma-separated baselines (flownet3d: the "
                                  "shipped FlowNet3D weights); '' for none."),
    period: float = typer.Option(0.1, "--period", help="Sweep period, s: flow = velocity x period."),
    warmup: int = typer.Option(1, "--warmup", help="Sweeps per log run but not scored."),
    max_sweeps: Optional[int] = typer.Option(None, "--max-sweeps", help="At most N sweeps per log."),
    lidar_topic: Optional[str] = typer.Option(None, "--lidar-topic", help="LiDAR topic (auto)."),
    untwist: bool = typer.Option(True, "--untwist/--no-untwist", help="Untwist sweeps (per-point time)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N for the checkpoints."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write the PNG plots."),
    force: bool = typer.Option(False, "--force", help="Replace results already in --out."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress lines."),
    objects: bool = typer.Option(True, "--objects/--no-objects", help="Also score the moving "
                                 "objects and tracks the checkpoints publish, on logs with /gt/boxes."),
):
    """Score checkpoints and baselines on labelled logs (the paper's Table 1 and more).

    Table 1 of the paper (EPE, EPE-dyn, AP, with and without road) plus Threeway and dynamic
    normalised EPE and ms/sweep, for checkpoints and baselines over labelled logs; and the
    checkpoints' moving objects and tracks (precision, recall, MOTA, ID switches).

    Examples:

    ```
    workbench eval --preset benchmark -o results
    workbench eval labelled/*.mcap -o results --weights mine=runs/a/final.safetensors
    ```
    """
    from workbench.eval import EvalConfig, MetricsConfig, ObjectMetricsConfig, run_eval
    from workbench.eval import simulate_benchmark as simulate
    from workbench.model import default_weights_path, weights_path

    named = {}
    for item in weights:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            _fail(ValueError(f"--weights takes NAME=PATH, got {item!r}"))
        named[name] = weights_path(path)
    if not weights and default_weights_path().is_file():
        named = {"AMDNet-RNN": default_weights_path()}
    config = EvalConfig(metrics=MetricsConfig(period_s=period), warmup_sweeps=warmup,
                        max_sweeps=max_sweeps, untwist=untwist, lidar_topic=lidar_topic,
                        objects=ObjectMetricsConfig() if objects else None)
    chosen = [b.strip() for b in baselines.split(",") if b.strip()]
    logs = list(logs or [])
    if preset is not None and preset != "benchmark":
        _fail(ValueError(f"--preset {preset!r}: eval takes 'benchmark', the held-out evaluation "
                         "preset; simulate other logs with `workbench simulate` and pass them as LOGS"))
    if simulate_benchmark:
        preset, sim_logs = "benchmark", simulate_benchmark
    if preset == "benchmark":
        logs += simulate(out / "logs", sim_logs, duration_s=sim_duration)
    if not logs:
        _fail(ValueError("give LOGS or --preset benchmark"))
    def progress(log: str, sweeps: int) -> None:
        if not quiet and sweeps % 10 == 0:
            typer.echo(f"{Path(log).name}: {sweeps} sweeps", err=True)

    _, files = run_eval(logs, out, weights=named, baselines=chosen, config=config, device=device,
                        overwrite=force, plots=plots, on_sweep=progress)
    typer.echo((out / "results.md").read_text())
    typer.echo("wrote " + ", ".join(str(f) for f in files))


@app.command("batch")
def batch_cmd(
    srcs: list[str] = typer.Argument(..., help="Logs: files, folders (recursive *.mcap), globs, "
                                               "URI list files (.txt/.list), s3:// prefixes."),
    out: Optional[str] = typer.Option(None, "--out", help="Output folder, local or s3:// "
                                                         "(required)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1,
                                          help="Worker processes / Ray actors (default: cores)."),
    engine: str = typer.Option("local", "--engine", help="local | ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray: auto or ray://host:port "
                                                                  "(default: a local cluster)."),
    weights: Optional[Path] = typer.Option(None, "--weights", help=_WEIGHTS_HELP),
    retry_failed: bool = typer.Option(False, "--retry-failed",
                                      help="Run failed and quarantined logs again."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List what would be processed."),
    force: bool = typer.Option(False, "--force", help="Redo logs that are already done."),
    state_dir: Optional[Path] = typer.Option(None, "--state-dir",
                                             help="Ledger folder (default OUT/.batch)."),
    lidar_topic: Optional[str] = typer.Option(None, "--lidar-topic", help="LiDAR topic (auto)."),
    pose_source: Optional[str] = typer.Option(None, "--pose-source", help="'tf' or a pose topic (auto)."),
    encoding: str = typer.Option("foxglove", "--encoding", help="foxglove | ros2 (new channels)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N (local engine)."),
    runtime: str = typer.Option("torch", "--runtime", help=_RUNTIME_HELP),
    onnx_graph: Optional[Path] = typer.Option(
        None, "--onnx-graph", help="With --runtime onnxruntime: run this graph (e.g. `workbench "
                                   "export --int8`) on every worker; part of each log's job key."),
    job_timeout: Optional[float] = typer.Option(
        None, "--job-timeout", help="Seconds one log may take on a worker before the worker is "
                                    "killed and the log retried, then quarantined (default: none)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    json_report: bool = typer.Option(False, "--json", help="Print the report as JSON."),
):
    """Annotate many logs into OUT, resumably: a re-run skips what is done.

    `workbench batch status DIR` is `workbench batch-status DIR`. Exit code 0 when every log
    is done, 3 when some failed or are quarantined (see `batch-status`), 2 on an error.

    Examples:

    ```
    workbench batch drives/ --out annotated/ --dry-run
    workbench batch s3://fleet/2024-05/ --out s3://fleet-motion/2024-05/ --workers 8
    ```
    """
    # --out is checked here, not by typer: `batch status DIR` has none.
    if srcs[0] == "status" and out is None and not Path("status").exists():
        return batch_status_cmd(srcs[1] if len(srcs) == 2 else _fail(ValueError(
            "usage: workbench batch status DIR")), state_dir=state_dir, rebuild=False,
            as_json=json_report)
    if out is None:
        _fail(ConfigError("missing option --out DIR: the output folder (local or s3://)"))
    from workbench.annotate import AnnotateConfig
    from workbench.batch import BatchConfig, EngineKind, run_batch
    from workbench.batch.display import batch_progress, print_report
    from workbench.annotate.outputs import Encoding

    try:
        kind, enc = EngineKind(engine), Encoding(encoding)
    except ValueError:
        raise typer.BadParameter(f"--engine must be local or ray and --encoding foxglove or "
                                 f"ros2, got {engine!r} and {encoding!r}")
    annotate = AnnotateConfig(lidar_topic=lidar_topic, pose_source=pose_source, encoding=enc,
                              device=device, runtime=_runtime(runtime),
                              onnx_graph=None if onnx_graph is None else onnx_graph.resolve())
    config = BatchConfig(out=out, workers=workers, engine=kind, address=address,
                         weights=None if weights is None else str(weights),
                         annotate=annotate, retry_failed=retry_failed, force=force,
                         dry_run=dry_run, state_dir=None if state_dir is None else str(state_dir),
                         job_timeout_s=job_timeout)
    with batch_progress(enabled=not quiet and not json_report and not dry_run) as progress:
        report = run_batch(srcs, config, progress=progress)
    if json_report:
        typer.echo(report.to_json())
    else:
        print_report(report)
    if not report.ok:
        raise typer.Exit(code=3)


@app.command("batch-status")
def batch_status_cmd(
    out: str = typer.Argument(..., help="A batch output folder (or the s3:// URI)."),
    state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Ledger folder."),
    rebuild: bool = typer.Option(False, "--rebuild",
                                 help="Rebuild a lost ledger from the done-sidecars first."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Summary table of a batch output folder's ledger (also `workbench batch status DIR`).

    Examples:

    ```
    workbench batch-status annotated/
    workbench batch status annotated/ --json
    ```
    """
    import json
    from dataclasses import asdict

    from workbench.batch import batch_status, rebuild_ledger
    from workbench.batch.display import print_status

    sd = None if state_dir is None else str(state_dir)
    if rebuild:
        n = rebuild_ledger(out, state_dir=sd)
        typer.echo(f"rebuilt {n} done logs from their sidecars", err=True)
    status = batch_status(out, state_dir=sd)
    if as_json:
        typer.echo(json.dumps({**asdict(status), "total": status.total}, indent=2))
    else:
        print_status(status)


@import_app.command("kitti")
def import_kitti_cmd(
    dataset_dir: Path = typer.Argument(..., help="KITTI odometry root (sequences/, poses/)."),
    out: Path = typer.Option(..., "-o", "--out", help="Output .mcap."),
    sequence: str = typer.Option("00", "--sequence", "-s", help="Sequence number, e.g. 00."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
):
    """KITTI odometry sequence -> ROS 2 MCAP (PointCloud2 + /tf).

    Examples:

    ```
    workbench import kitti ~/data/kitti-odometry -s 00 -o kitti00.mcap
    ```
    """
    from workbench.importers import import_kitti

    s = import_kitti(dataset_dir, out, sequence=sequence, overwrite=force)
    typer.echo(f"wrote {s.path}: {_sweeps_points(s)}")


@import_app.command("av2")
def import_av2_cmd(
    log_dir: Path = typer.Argument(..., help="One Argoverse 2 sensor log folder."),
    out: Path = typer.Option(..., "-o", "--out", help="Output .mcap."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
):
    """Argoverse 2 sensor log -> ROS 2 MCAP (PointCloud2 + /tf + /gt ground truth).

    Examples:

    ```
    workbench import av2 ~/data/av2/sensor/val/7fab2350 -o av2-7fab2350.mcap
    ```
    """
    from workbench.importers import import_av2

    s = import_av2(log_dir, out, overwrite=force)
    typer.echo(f"wrote {s.path}: {_sweeps_points(s)}, ground truth for "
               f"{_plural(s.notes['gt_sweeps'], 'sweep')}")


# typer vendors click in newer releases: its usage errors are whatever typer.BadParameter is.
_ClickException = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
_signalled: list[int] = []


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line in the CLI's style, without the source path and code line."""
    typer.secho(f"warning: {message}", fg=typer.colors.YELLOW, err=True)


def _terminate(signum, frame) -> None:
    """SIGTERM takes Ctrl-C's path (KeyboardInterrupt): every `with` and `finally` on the way
    out runs, so temp files are removed and threads and children stopped."""
    signal.signal(signum, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    _signalled.append(signum)
    raise KeyboardInterrupt


def main() -> None:  # pragma: no cover
    """The console script: `app` with the process manners of the module docstring."""
    before = signal.signal(signal.SIGTERM, _terminate), warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        _run()
    finally:
        signal.signal(signal.SIGTERM, before[0])
        warnings.showwarning = before[1]


def _run() -> None:
    try:
        code = app(standalone_mode=False)
    except WorkbenchError as e:
        # Outside the typer app a typer.Exit would surface as a traceback: exit directly.
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except _ClickException as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # the help was printed
            sys.exit(e.exit_code)
        ctx = getattr(e, "ctx", None)
        hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        typer.secho(f"error: {e.format_message()}{hint}", fg=typer.colors.RED, err=True)
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.secho("aborted", err=True)
        sys.exit(1)
    if _signalled:
        sys.exit(128 + _signalled[0])
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
