"""Reading LiDAR logs: `open_log(path).sweeps()` streams `Sweep`s with their ego poses.

    log = open_log("drive.mcap")            # auto-detects the LiDAR topic and pose source
    for sweep in log.sweeps():
        sweep.points, sweep.fields, sweep.world_from_sensor

Everything else (decoders, pose sources, the writer) lives in the submodules.
"""

from readers.log import Log, MissingPose, open_log
from readers.posetrack import PoseTrack
from readers.sweep import TIME_FIELD, Sweep

__all__ = ["Log", "MissingPose", "PoseTrack", "Sweep", "TIME_FIELD", "open_log"]
