"""What the report keeps of each zone for the job summary (JSON-ready dicts)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cell.jobs import ZoneOutcome
from motion.plan import SkippedIntersection, TyingPlan

F64 = npt.NDArray[np.float64]


def skipped_json(skipped: tuple[SkippedIntersection, ...]) -> list[dict[str, Any]]:
    """The intersections a plan leaves out, with the planner's reason."""
    return [{"intersection": s.intersection, "reason": s.reason} for s in skipped]


def plan_summary(plan: TyingPlan) -> dict[str, Any]:
    """Duration, tied and skipped intersections and the time by segment kind."""
    return {
        "duration_s": plan.duration_s,
        "tied": list(plan.tied),
        "skipped": skipped_json(plan.skipped),
        "by_kind_s": plan.duration_by_kind(),
    }


def zone_summary(job_id: str, out: ZoneOutcome, world_T_base: F64 | None) -> dict[str, Any]:
    """The zone's perception result, plan summary and where the base stood (sim world)."""
    return {
        "job_id": job_id,
        "perception": out.perception.to_json() if out.perception is not None else None,
        "plan": None if out.plan is None else plan_summary(out.plan),
        "world_T_base": None if world_T_base is None else world_T_base.tolist(),
    }
