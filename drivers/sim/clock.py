"""The simulation clock: real time, scaled real time, or as fast as possible.

- `time_scale == 1`: sim time follows the monotonic wall clock (hardware-in-the-loop dry
  runs next to real devices).
- `time_scale > 0`: sim time runs `time_scale` times faster than the wall clock; `sleep_s`
  sleeps the correspondingly shorter wall time.
- `time_scale == 0`: as fast as possible. Sim time is virtual and only advances when a
  twin sleeps (or `advance_s` is called); `sleep_s` returns at once. This is a stepped,
  single-writer clock: meant for dry runs and tests driven from one thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from rebar_common.errors import ConfigError


class SimClock:
    """`wall_clock` and `wall_sleep` (monotonic seconds; the `time` module's by default) are
    what a scaled clock follows; a test passes fakes to check the scaling without waiting."""

    def __init__(
        self,
        time_scale: float = 0.0,
        start_s: float = 0.0,
        *,
        wall_clock: Callable[[], float] = time.monotonic,
        wall_sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not math.isfinite(time_scale) or time_scale < 0.0:
            raise ConfigError(f"time_scale={time_scale!r}: expected >= 0 (0 = as fast as possible)")
        self.time_scale = float(time_scale)
        self._start_s = float(start_s)
        self._wall_clock = wall_clock
        self._wall_sleep = wall_sleep
        self._wall0 = wall_clock()
        self._virtual_s = float(start_s)
        self._lock = threading.Lock()

    @property
    def is_virtual(self) -> bool:
        return self.time_scale == 0.0

    def now_s(self) -> float:
        if self.is_virtual:
            with self._lock:
                return self._virtual_s
        return self._start_s + (self._wall_clock() - self._wall0) * self.time_scale

    def sleep_s(self, duration_s: float) -> None:
        if not duration_s > 0.0:
            return
        if self.is_virtual:
            self.advance_s(duration_s)
        else:
            self._wall_sleep(duration_s / self.time_scale)

    def sleep_until_s(self, t_s: float) -> None:
        self.sleep_s(t_s - self.now_s())

    def advance_s(self, duration_s: float) -> None:
        """Move virtual time forward (a no-op for a wall-clock-driven clock)."""
        if self.is_virtual and duration_s > 0.0:
            with self._lock:
                self._virtual_s += duration_s

    def wall_timeout_s(self, sim_duration_s: float) -> float:
        """Wall-clock seconds that `sim_duration_s` of sim time takes (0 when virtual)."""
        return 0.0 if self.is_virtual else sim_duration_s / self.time_scale


class HandOverClock(SimClock):
    """A virtual clock that, the first time sim time reaches `at_s`, sets `reached` and
    waits (at most `wait_s` of wall time) for `resume`: another thread acts at an exact
    sim time (a stop in the middle of a move) without sleeps or races."""

    def __init__(self, at_s: float, wait_s: float = 5.0) -> None:
        super().__init__(time_scale=0.0)
        self.at_s = at_s
        self.wait_s = wait_s
        self.reached = threading.Event()
        self.resume = threading.Event()

    def sleep_s(self, duration_s: float) -> None:
        super().sleep_s(duration_s)
        if self.now_s() >= self.at_s and not self.reached.is_set():
            self.reached.set()
            self.resume.wait(self.wait_s)
