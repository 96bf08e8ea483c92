"""Reading LiDAR logs: `open_log(path).sweeps()` streams `Sweep`s with their ego poses.

    log = open_log("drive.mcap")            # auto-detects the LiDAR topic and pose source
    for sweep in log.sweeps():
        sweep.points, sweep.fields, sweep.world_from_sensor

Everything else (decoders, pose sources, the writer) lives in the submodules. The package also
holds the project's one MCAP writer, `readers.writer.LogWriter` (atomic output, chunked and
indexed, input records copied byte for byte): annotate, the importers, the simulator,
pseudo-label and the bag conversion all write through it, next to the readers whose chunk and
schema handling it shares.
"""

from readers.log import Log, MissingPose, open_log
from readers.posetrack import PoseTrack
from readers.sweep import TIME_FIELD, Sweep

__all__ = ["Log", "MissingPose", "PoseTrack", "Sweep", "TIME_FIELD", "open_log"]
