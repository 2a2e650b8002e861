"""The job report: per-zone overlays and plan plots, a summary of each zone, and an MCAP
recording (foxglove-sdk).

| module     | what                                                                  |
|------------|-----------------------------------------------------------------------|
| `recorder` | `JobRecorder`, the service hooks that drive the rest                  |
| `images`   | `overlay_zone<k>.png` (perception overlay + pose axes), `plan_zone<k>.png` |
| `summary`  | the per-zone dicts the demo writes into `summary.json`                |
| `mcap`     | `job.mcap`: frames, transforms, the planned trajectory, the base's path |
| `live`     | `LiveView`: the same channels live over foxglove's WebSocket server (`serve --live`) |
"""

from cell.report.images import plan_image
from cell.report.recorder import JobRecorder

__all__ = ["JobRecorder", "plan_image"]
