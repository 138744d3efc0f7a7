"""vpd_fleet: vpd's batch passes (infer, open-loop replay, sweep cells) as Ray tasks, one per log
or cell, on a local machine or any Ray cluster whose nodes share a file system. The tasks run
the `vpd` binary ($VPD_BIN or PATH) and write the same files as the local commands, plus
DIR/manifest.json (inputs and their sha256s, model, vpd version, status, attempts and timings per
log or cell), which is also what a second run resumes from.

    import vpd_fleet
    vpd_fleet.infer(["a.mcap", "b.mcap"], "out/")  # a local cluster for the call; the summary
    vpd_fleet.connect("auto")                       # or join one for several calls ("ray://head:10001")
    vpd_fleet.sweep(["--controllers", "vpc-cilqr,cilqr", "--speeds", "50,60"], "out/sweep")
"""
from .core import FLEET_VERSION as __version__, ClusterError, UsageError, connect
from .passes import infer, replay, sweep

__all__ = ["connect", "infer", "replay", "sweep", "ClusterError", "UsageError", "__version__"]
