"""Multi-zone cage jobs across restarts and odometry resets (issue 18 item 3).

A restarted service (or a rebooted base controller) starts its odometry at 0 again, so
nothing journalled in the odometry frame of an earlier process may be used to carry a zone
over. These tests kill a 3-zone cage job with SIGKILL at every phase (docking, perceiving,
planning, tying, right after a `started` row, moving), resume it in a new service process
on the same journal each time, and check the ground truth of where the simulated tool
actually fired: every crossing of the three zones tied once, none twice, none skipped, and
the one whose tie was `started` when the service died never fired at.

The service runs in a child process (`_CHILD`: a `CellService` with hooks that SIGKILL the
process at a chosen point, deterministically, from inside the job). Each fire of the sim
tool and each `started` row is appended to a ground-truth log with its true world position
(`os.write`, so it survives the kill). The tests wait for the child to exit (it kills
itself, or exits when the job ends), never on sleeps; the sim clock is virtual.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cell.assembly import CAGE_DISTANCE_M, DEFAULT_STANDOFF_M, START_OFFSET, build_cell
from cell.config import config_from_dict
from cell.jobs import JobRunner
from cell.journal import Journal
from cell.schemas import JobState

REPO = Path(__file__).resolve().parents[2]
HALF = {"fx": 455.0, "fy": 455.0, "cx": 320.0, "cy": 180.0, "width": 640, "height": 360}
#: The simulated cage's bar spacing (columns along world y, rows in z).
SPACING_M = 0.15

# The child: a cell service on the journal, killed (SIGKILL, by itself) at one point.
_CHILD = r"""
import json, os, signal, sys, time
import numpy as np
from cell.config import config_from_dict
from cell.service import CellService, free_tcp_endpoint
from cell.jobs.records import MoveRecord
from cell.schemas import TERMINAL_STATES

journal, truth, kill, out = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4]
cfg = config_from_dict({
    "cell_id": "zones",
    "camera": {"intrinsics": json.loads(sys.argv[5])},
    "zenoh": {"listen": [free_tcp_endpoint()]},
    "sim": {"time_scale": 0.0},
    "journal_path": journal,
})
svc = CellService(cfg)
cell, runner = svc.cell, svc.runner
fd = os.open(truth, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
tcp = np.array([0.0, 0.0, cfg.robot.tcp_offset_m, 1.0])
counts = {}

def log(kind, **kw):
    p = (cell.world.world_T_flange() @ tcp)[:3]
    os.write(fd, (json.dumps({"ev": kind, "world": p.tolist(), "pid": os.getpid(), **kw}) + "\n").encode())

def die(why):
    os.write(fd, (json.dumps({"ev": "killed", "at": why, "pid": os.getpid()}) + "\n").encode())
    os.kill(os.getpid(), signal.SIGKILL)

def rec():
    jobs = runner.list()
    return jobs[0] if jobs else None

def hit(key):
    counts[key] = counts.get(key, 0) + 1
    return counts[key] == kill.get("nth", 1)

def on_phase(job_id, phase):
    r = rec()
    if kill.get("phase") == phase and r.zone == kill["zone"] and hit("phase"):
        die(phase)

def on_event(ev):
    if ev["type"] == "intersection" and kill.get("after_tie") == ev["intersection"]["zone"]:
        if hit("tie"):
            die("after a tie")

def on_base_motion(_t):
    r = rec()
    m = kill.get("move")
    if m is None or str(r.state) != "moving" or r.zone != m["zone"]:
        return
    st = MoveRecord.read(svc.journal, r.job_id)
    if st is not None and st.leg == m["leg"] and abs(st.done) >= m["done"]:
        die("moving")

real_started = svc.journal.tie_started
def tie_started(job_id, zone, order, pos):
    real_started(job_id, zone, order, pos)
    log("started", zone=zone)
    if kill.get("started") == zone and hit("started"):
        die("started")
svc.journal.tie_started = tie_started

real_tie = cell.tool.tie
def tie(*args, **kw):
    res = real_tie(*args, **kw)
    log("fired", status=str(res.status.value))
    return res
cell.tool.tie = tie

runner.on_phase, runner.on_event, runner.on_base_motion = on_phase, on_event, on_base_motion
svc.start()
r = rec()
if r is None:
    r = runner.submit({"kind": "cage", "zones": 3, "zone_width_m": 0.45})
final = runner.wait(r.job_id, 240.0)
with open(out, "w") as f:
    json.dump(final.model_dump(mode="json"), f)
svc.close()
"""

#: Where each run of the child dies, in order (one job, resumed after each kill).
KILLS: list[dict[str, Any]] = [
    {"started": 0, "nth": 2},  # tying zone 0, right after the 2nd `started` row
    {"move": {"zone": 0, "leg": 1, "done": 0.2}},  # moving: mid-drive toward zone 1
    {"phase": "docking/perceiving", "zone": 1},  # docking zone 1
    {"phase": "perceiving", "zone": 1},  # perceiving zone 1 (its capture not journalled)
    {"phase": "planning", "zone": 1},  # planning zone 1 (its capture journalled)
    {"started": 1, "nth": 3},  # tying zone 1, right after a `started` row
    {"move": {"zone": 1, "leg": 0, "done": 0.6}},  # moving: mid-turn toward zone 2
    {"phase": "tying", "zone": 2},  # tying zone 2 before its first tie
    {"after_tie": 2, "nth": 2},  # tying zone 2, after its 2nd tie was journalled
    {},  # to the end
]


def _run_child(tmp: Path, kill: dict[str, Any]) -> int:
    out = tmp / "final.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _CHILD,
            str(tmp / "journal.sqlite"),
            str(tmp / "truth.jsonl"),
            json.dumps(kill),
            str(out),
            json.dumps(HALF),
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=(tmp / "serve.log").open("ab"),
        stderr=subprocess.STDOUT,
        timeout=120,
    )
    return proc.returncode


def _check_coverage(fired: np.ndarray, keep_out: np.ndarray, zones: int) -> None:
    """Ground truth: every crossing of `zones` zones (3 columns each) once."""
    everything = np.vstack([fired, keep_out]) if len(keep_out) else fired
    gaps = np.linalg.norm(everything[:, None] - everything[None], axis=2)
    gaps += 9.0 * np.eye(len(everything))
    i, j = np.unravel_index(np.argmin(gaps), gaps.shape)
    assert gaps.min() > 0.1, (
        f"a crossing was tied twice (or a `started` one tied again): "
        f"{everything[i].round(3)} and {everything[j].round(3)}"
    )
    columns = np.unique(np.round(everything[:, 1] / SPACING_M))
    rows = np.unique(np.round(everything[:, 2] / SPACING_M))
    assert len(columns) == 3 * zones and np.all(np.diff(columns) == 1), columns
    assert len(everything) == len(columns) * len(rows), (
        f"{len(columns) * len(rows) - len(everything)} crossing(s) left untied"
    )


@pytest.mark.timeout(110)
def test_cage_job_killed_at_every_phase_resumes_without_tying_twice_or_skipping(
    tmp_path: Path,
) -> None:
    ended_early: str | None = None
    for kill in KILLS:
        rc = _run_child(tmp_path, kill)
        log = (tmp_path / "serve.log").read_text(errors="replace")
        if rc == 0 and kill:  # the job ended before the planned kill: check what it did
            ended_early = json.dumps(kill)
            break
        assert rc == (-9 if kill else 0), f"rc={rc} at {kill}:\n{log[-4000:]}"
    truth = [json.loads(line) for line in (tmp_path / "truth.jsonl").read_text().splitlines()]
    fired = np.array([t["world"] for t in truth if t["ev"] == "fired"])
    # The `started` rows the service died on: the tool never fired there.
    died_on: list[list[float]] = []
    for k, t in enumerate(truth):
        if t["ev"] == "started" and truth[k + 1 : k + 2] and truth[k + 1]["ev"] == "killed":
            died_on.append(t["world"])
    assert len(died_on) == 2
    keep_out = np.array(died_on)
    near = np.linalg.norm(fired[:, None] - keep_out[None], axis=2)
    assert near.min() > 0.1, "a crossing journalled `started` was tied again"
    _check_coverage(fired, keep_out, zones=3)
    # Every planned kill happened where planned (the job did not end early).
    assert ended_early is None, f"the job ended before the kill at {ended_early}"
    assert sum(1 for t in truth if t["ev"] == "killed") == len(KILLS) - 1

    final = json.loads((tmp_path / "final.json").read_text())
    assert final["state"] == "done", final["reason"]
    ix = final["results"]["intersections"]
    keys = [(i["zone"], i["order"]) for i in ix]
    assert len(keys) == len(set(keys)), "an intersection is listed twice"
    assert sorted(i["tie"] for i in ix if i["tie"] != "ok") == ["unknown", "unknown"]
    assert sum(1 for i in ix if i["tie"] == "ok") == len(fired)
    assert final["progress"]["done"] == final["progress"]["total"] == len(fired) + 2


# -- in-process: the base controller reboots mid-job --------------------------------------


@pytest.fixture
def runner(tmp_path: Path) -> Any:
    made: list[JobRunner] = []

    def make(**drivers: Any) -> JobRunner:
        cfg = config_from_dict({"camera": {"intrinsics": HALF}, "drivers": drivers})
        dx, _, yaw = START_OFFSET
        cell = build_cell(cfg, start_pose=(CAGE_DISTANCE_M - DEFAULT_STANDOFF_M + dx, 0.02, yaw))
        cell.connect()
        r = JobRunner(cell, Journal(tmp_path / f"j{len(made)}.sqlite"))
        r.start()
        made.append(r)
        return r

    yield make
    for r in made:
        r.shutdown()
        r.cell.close()
        r.journal.close()


def _fired_world(r: JobRunner) -> np.ndarray:
    tcp = np.array([0.0, 0.0, r.cell.config.robot.tcp_offset_m, 1.0])
    return np.array([(T @ tcp)[:3] for T in r.cell.tool.world_T_flange_at_ties])


@pytest.mark.timeout(60)
def test_odometry_reset_mid_job_ties_every_crossing_once(runner: Any) -> None:
    from cell.jobs.records import MoveRecord

    r = runner()
    resets: list[str] = []
    job: dict[str, str] = {}

    def on_base_motion(_t: float) -> None:
        if "id" not in job:
            return
        rec = r.get(job["id"])
        st = MoveRecord.read(r.journal, rec.job_id)
        # The controller reboots halfway through the drive toward zone 1, and during the
        # first quarter turn toward zone 2 (deterministic: sim clock, the job's own
        # journal).
        for name, zone, leg, done in (("drive", 0, 1, 0.2), ("turn", 1, 0, 0.7)):
            if (
                name not in resets
                and rec.state == JobState.MOVING
                and rec.zone == zone
                and st is not None
                and st.leg == leg
                and abs(st.done) >= done
            ):
                resets.append(name)
                r.cell.base.inject_odometry_reset()

    r.on_base_motion = on_base_motion
    with r._lock:  # the hook must know the job before its first base move
        rec = r.submit({"kind": "cage", "zones": 3, "zone_width_m": 0.45})
        job["id"] = rec.job_id
    done = r.wait(rec.job_id, 50)
    assert done.state == JobState.DONE, (done.reason, resets)
    assert resets == ["drive", "turn"]
    _check_coverage(_fired_world(r), np.zeros((0, 3)), zones=3)
    # The base stands two zone widths along the cage from where it started, not more.
    assert abs(float(r.cell.world.world_T_base[1, 3]) - (0.02 - 2 * 0.45)) < 0.02


@pytest.mark.timeout(60)
def test_a_seam_that_cannot_be_registered_fails_the_job(runner: Any) -> None:
    # Odometry 18 % long: the base drives 6.9 cm short of a zone width, nearly half a
    # bar spacing: whether zone 0's seam column is the one 7 cm to one side or 8 cm to
    # the other cannot be told from the grid. The job must fail, not guess.
    r = runner(base={"params": {"noise": {"v_scale_error": 0.18}}})
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "zone_width_m": 0.45}).job_id, 50)
    assert rec.state == JobState.FAILED
    assert rec.reason is not None and rec.reason.startswith("seam_unregistered: "), rec.reason
    assert rec.results.zones_done == 1


@pytest.mark.timeout(60)
def test_zones_that_do_not_overlap_fail_instead_of_leaving_a_gap(runner: Any) -> None:
    # Zones 0.9 m wide: zone 1 sees nothing zone 0 saw, and crossings between the two
    # views are never perceived by either; the job must not end `done`.
    r = runner()
    rec = r.wait(r.submit({"kind": "cage", "zones": 2, "zone_width_m": 0.9}).job_id, 50)
    assert rec.state == JobState.FAILED
    assert rec.reason is not None and rec.reason.startswith("seam_unregistered: "), rec.reason
    assert "shared" in rec.reason


# -- registration (pure) ----------------------------------------------------------------


def _grid(y0: float, n_cols: int) -> np.ndarray:
    return np.array(
        [[1.5, y0 + c * SPACING_M, z] for c in range(n_cols) for z in (0.62, 0.77, 0.93)]
    )


def test_register_seam_finds_the_offset_and_refuses_what_it_cannot_tell() -> None:
    from cell.jobs.registration import SeamUnregistered, register_seam

    before = _grid(0.0, 4)
    now = _grid(0.30, 4)  # shares two columns with `before`
    off = register_seam(now + np.array([0.0, 0.03, 0.0]), before)
    np.testing.assert_allclose(off, [0.0, -0.03, 0.0], atol=1e-9)
    with pytest.raises(SeamUnregistered, match="shared"):
        register_seam(_grid(0.6, 4), before)  # no overlap
    with pytest.raises(SeamUnregistered, match="ambiguous"):
        register_seam(now + np.array([0.0, 0.068, 0.0]), before)  # nearly half a spacing off
    noisy = now.copy()
    noisy[::2, 1] += 0.05
    with pytest.raises(SeamUnregistered, match="residual"):
        register_seam(noisy, before)


def test_a_column_on_a_band_edge_is_in_or_out_whole() -> None:
    """A grid column standing on the far edge of the last zone's band: millimetres of pose
    noise put two of its crossings inside and one outside, and the one outside was neither
    tied nor reported (a 2-zone job ended `done` with 17 of 18). Membership is per column."""
    import numpy as np

    from cell.jobs.registration import select_in_cage, untied_in_bands

    band = 0.45
    edge = -0.45 - band / 2  # the outer edge of zone 1's band, centred at -0.45
    col = [
        np.array([0.0, edge + dy, z]) for dy, z in ((0.0004, 0.62), (-0.0006, 0.78), (0.0002, 0.93))
    ]
    inner = [np.array([0.0, -0.52, z]) for z in (0.62, 0.78, 0.93)]
    keep, _ = select_in_cage(col + inner, -0.45, band, 1.0, [])
    chosen = {k for k in keep if k < 3}
    assert chosen in (set(), {0, 1, 2}), chosen
    assert set(range(3, 6)) <= set(keep)
    # And the completeness check agrees with the selection: the column is in a band exactly
    # when it was selected, so a column left untied is reported.
    pose = type("P", (), {"seen_m": [p.tolist() for p in col + inner]})()
    untied = untied_in_bands({1: pose}, [0.0, -0.45], band, [], [])  # type: ignore[dict-item]
    assert len(untied.get(1, [])) == 3 + (3 if chosen else 0)
