"""`JobRecorder`: the service's `on_zone` and `on_base_motion` hooks that write the report.

At each zone it writes the zone's PNGs (`images`), keeps its summary for the job's
`summary.json` (`summary`) and logs it to `job.mcap` (`mcap`); while the base moves it logs
the base's path. A report problem is collected in `errors`, never raised into the job.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from cell.assembly import Cell
from cell.jobs import ZoneOutcome
from cell.report.images import write_zone_images
from cell.report.mcap import McapRecording
from cell.report.summary import zone_summary

log = logging.getLogger("cell.report")  # the name it had as one module

MCAP_NAME = "job.mcap"


class JobRecorder:
    """Collects the zones of one job for the report and records them to MCAP."""

    def __init__(self, out_dir: Path, cell: Cell, mcap: bool = True) -> None:
        self.out_dir = out_dir
        self.cell = cell
        #: zone -> `summary.zone_summary` of it.
        self.zones: dict[int, dict[str, Any]] = {}
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._mcap = McapRecording(out_dir / MCAP_NAME, cell) if mcap else None

    @property
    def base_poses_recorded(self) -> int:
        return 0 if self._mcap is None else self._mcap.base_poses_recorded

    def on_zone(self, job_id: str, out: ZoneOutcome) -> None:
        """Called by the job runner after planning each zone; never raises."""
        try:
            world = self.cell.world
            world_T_base = world.world_T_base if world is not None else None
            with self._lock:
                write_zone_images(self.out_dir, out, self.cell.robot.joint_names)
                self.zones[out.zone] = zone_summary(job_id, out, world_T_base)
                if self._mcap is not None:
                    self._mcap.log_zone(out, world_T_base)
        except Exception as err:  # a report problem must not fail the job
            log.exception("report: zone %d", out.zone)
            self.errors.append(f"zone {out.zone}: {type(err).__name__}: {err}")

    def on_base_motion(self, t_s: float) -> None:
        """Called by the job runner every control period while the base moves; logs the
        base pose at most every 0.1 s. Never raises."""
        if self._mcap is None:
            return
        try:
            self._mcap.log_base_pose(t_s)
        except Exception as err:  # a report problem must not stop the base
            self.errors.append(f"base motion: {type(err).__name__}: {err}")

    def close(self) -> None:
        if self._mcap is not None:
            self._mcap.close()
