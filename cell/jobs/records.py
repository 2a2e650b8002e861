"""Typed records of what the job runner keeps in the journal's key/value table.

The runner used to write and read bare dicts; these dataclasses are the same JSON on disk
(so a journal written before still resumes), with one place that parses and checks it.

- `MoveRecord` (`move/<job_id>`): the move between two zones as it goes (leg and progress
  within it, and the cage surface in the move's start frame), so a restarted service
  finishes the same move instead of starting it again.
- `ZonePose` (`cage/<job_id>/<zone>`): a zone's last capture registered against the cage:
  the base pose in the job's cage frame and every crossing it perceived, in that frame
  (`cell.jobs.registration`); what a restarted service places the next zone by.
- `ZoneCapture` (`zone/<job_id>/<zone>`): the odometry and crossings of a zone's capture, as
  journals before the cage frame held them; read by nothing now (the odometry frame of a
  process does not survive it).
- `SimState` (`sim_state`): the simulated robot's pose and joints, so a restarted sim
  stands where the old one stopped (read back by `cell.service`).
- `TieOutcome`: the `result` of a tie row (`Journal.tie_finished`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.journal import Journal
from motion.collision import CagePlane
from rebar_common.errors import JobError

SIM_STATE_KEY = "sim_state"


class JournalRecordError(JobError):
    """A journal record the runner must act on is there but unreadable."""

    code = "journal_record"


def move_key(job_id: str) -> str:
    return f"move/{job_id}"


def zone_key(job_id: str, zone: int) -> str:
    return f"zone/{job_id}/{zone}"


def zone_pose_key(job_id: str, zone: int) -> str:
    return f"cage/{job_id}/{zone}"


def _floats(value: Any, n: int | None, what: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
        raise JournalRecordError(
            f"journal: {what} is {value!r}, expected {n or 'a list of'} numbers"
        )
    try:
        return [float(v) for v in value]
    except (TypeError, ValueError):
        raise JournalRecordError(f"journal: {what} is {value!r}, expected numbers") from None


@dataclass(frozen=True)
class MoveRecord:
    """A move between zones: after `zone`, on leg `leg` with `done` (m or rad) of it
    driven; `cage` is the cage surface (point, normal) in the move's start frame."""

    zone: int
    leg: int
    done: float
    cage: tuple[list[float], list[float]] | None

    @classmethod
    def starting(cls, zone: int, cage: CagePlane | None) -> MoveRecord:
        js = None if cage is None else (cage.point_m.tolist(), cage.normal.tolist())
        return cls(zone, 0, 0.0, js)

    def at(self, leg: int, done: float) -> MoveRecord:
        return MoveRecord(self.zone, leg, done, self.cage)

    def cage_plane(self) -> CagePlane | None:
        if self.cage is None:
            return None
        return CagePlane(np.asarray(self.cage[0]), np.asarray(self.cage[1]))

    def to_json(self) -> dict[str, Any]:
        return {
            "zone": self.zone,
            "leg": self.leg,
            "done": self.done,
            "cage": None if self.cage is None else [self.cage[0], self.cage[1]],
        }

    @classmethod
    def from_json(cls, value: Any) -> MoveRecord | None:
        """None when there is no record; a record that is there but malformed raises
        (finishing a move from a wrong leg would shift the next zone)."""
        if not isinstance(value, dict):
            return None
        try:
            cage_js = value.get("cage")
            cage = (
                None
                if not cage_js
                else (
                    _floats(cage_js[0], 3, "move cage point"),
                    _floats(cage_js[1], 3, "move cage normal"),
                )
            )
            return cls(int(value["zone"]), int(value["leg"]), float(value["done"]), cage)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise JournalRecordError(f"journal: unreadable move record {value!r}: {err}") from None

    @classmethod
    def read(cls, journal: Journal, job_id: str) -> MoveRecord | None:
        return cls.from_json(journal.get_value(move_key(job_id)))

    def write(self, journal: Journal, job_id: str) -> None:
        journal.set_value(move_key(job_id), self.to_json())

    @staticmethod
    def clear(journal: Journal, job_id: str) -> None:
        journal.set_value(move_key(job_id), None)


@dataclass(frozen=True)
class ZoneCapture:
    """What a zone saw at its capture: the odometry (x_m, y_m, yaw_rad) and every crossing
    it perceived (base frame, m)."""

    odom: tuple[float, float, float]
    seen_m: list[list[float]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"odom": list(self.odom), "seen_m": self.seen_m}

    @classmethod
    def from_json(cls, value: Any) -> ZoneCapture | None:
        """None when missing or unusable (the zone is then not registered, with a warning)."""
        if not (isinstance(value, dict) and len(value.get("odom", [])) == 3):
            return None
        try:
            x, y, yaw = (float(v) for v in value["odom"])
            seen = [_floats(p, 3, "seen crossing") for p in value.get("seen_m", [])]
        except (TypeError, ValueError, JournalRecordError):
            return None
        return cls((x, y, yaw), seen)

    @classmethod
    def read(cls, journal: Journal, job_id: str, zone: int) -> ZoneCapture | None:
        return cls.from_json(journal.get_value(zone_key(job_id, zone)))

    def write(self, journal: Journal, job_id: str, zone: int) -> None:
        journal.set_value(zone_key(job_id, zone), self.to_json())


@dataclass(frozen=True)
class ZonePose:
    """A zone's capture in the job's cage frame: `pose` the base (x_m, y_m, yaw_rad),
    `seen_m` every crossing it perceived (m), `plane_x_m` where the front layer lies along
    x, and the registration: `shift_m` the correction applied to the prediction and
    `shared` how many crossings it was measured on (0 for the capture that defined the
    frame)."""

    pose: tuple[float, float, float]
    plane_x_m: float
    seen_m: list[list[float]] = field(default_factory=list)
    shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shared: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "pose": list(self.pose),
            "plane_x_m": self.plane_x_m,
            "seen_m": self.seen_m,
            "shift_m": list(self.shift_m),
            "shared": self.shared,
        }

    @classmethod
    def from_json(cls, value: Any) -> ZonePose | None:
        """None when there is none; one that is there but malformed raises (placing a zone
        by a wrong pose would tie twice)."""
        if value is None:
            return None
        if not isinstance(value, dict):
            raise JournalRecordError(f"journal: unreadable zone pose {value!r}")
        try:
            x, y, yaw = _floats(value.get("pose"), 3, "zone pose")
            sx, sy, sz = _floats(value.get("shift_m", [0.0, 0.0, 0.0]), 3, "zone shift")
            seen = [_floats(p, 3, "seen crossing") for p in value.get("seen_m", [])]
            return cls(
                (x, y, yaw),
                float(value["plane_x_m"]),
                seen,
                (sx, sy, sz),
                int(value.get("shared", 0)),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise JournalRecordError(f"journal: unreadable zone pose {value!r}: {err}") from None

    @classmethod
    def read(cls, journal: Journal, job_id: str, zone: int) -> ZonePose | None:
        return cls.from_json(journal.get_value(zone_pose_key(job_id, zone)))

    @classmethod
    def read_all(cls, journal: Journal, job_id: str, zones: int) -> dict[int, ZonePose]:
        """The registered zones of a job among zones 0 .. zones-1."""
        out: dict[int, ZonePose] = {}
        for k in range(zones):
            p = cls.read(journal, job_id, k)
            if p is not None:
                out[k] = p
        return out

    def write(self, journal: Journal, job_id: str, zone: int) -> None:
        journal.set_value(zone_pose_key(job_id, zone), self.to_json())


@dataclass(frozen=True)
class SimState:
    """The simulated robot: base pose in the world and arm joints."""

    x_m: float
    y_m: float
    yaw_rad: float
    q_rad: list[float]

    def to_json(self) -> dict[str, Any]:
        return {"x_m": self.x_m, "y_m": self.y_m, "yaw_rad": self.yaw_rad, "q_rad": self.q_rad}

    def write(self, journal: Journal) -> None:
        journal.set_value(SIM_STATE_KEY, self.to_json())


@dataclass(frozen=True)
class TieOutcome:
    """The `result` of a finished tie row (empty while the row is `started`)."""

    base_T_tcp: list[list[float]] | None = None
    message: str = ""
    timings_s: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"base_T_tcp": self.base_T_tcp, "message": self.message, "timings_s": self.timings_s}

    @classmethod
    def from_json(cls, value: Any) -> TieOutcome:
        v = value if isinstance(value, dict) else {}
        return cls(v.get("base_T_tcp"), v.get("message", ""), v.get("timings_s", {}))
