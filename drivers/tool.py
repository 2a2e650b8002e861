"""The tying tool over its serial controller (protocol: docs/protocols.md).

A tie is trigger -> `TieAccepted` -> `TieDone`. Lost frames are handled without ever tying
twice: a retried trigger reuses its SEQ (the tool re-acknowledges instead of starting a new
cycle), and while waiting for `TieDone` the driver polls `Status`, which names the SEQ and
result of the last finished tie. `stop()` sends `Abort` from any thread (the link lets it
interleave with a `tie()` waiting for `TieDone`); the tool then ends the cycle and the
waiting `tie()` returns `aborted`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TypeVar

from drivers.errors import DeviceFault, DriverConfigError, NotConnected
from drivers.interfaces import (
    DEFAULT_TIE_CYCLE_S,
    StopCounter,
    TieResult,
    TieStatus,
    ToolStatus,
    TyingTool,
)
from drivers.protocol import tool_protocol as tp
from drivers.protocol.link import Refused, SerialLink
from drivers.protocol.messages import NACK_BUSY, NACK_FAULTED, Message
from rebar_common.errors import DriverError

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

_RESULTS = {
    tp.RESULT_OK: TieStatus.OK,
    tp.RESULT_JAM: TieStatus.JAM,
    tp.RESULT_NO_WIRE: TieStatus.NO_WIRE,
    tp.RESULT_FAULT: TieStatus.FAULT,
    tp.RESULT_ABORTED: TieStatus.ABORTED,
}
_FAULT_RESULTS = {tp.FAULT_JAM: TieStatus.JAM, tp.FAULT_NO_WIRE: TieStatus.NO_WIRE}


@dataclass(frozen=True)
class SerialToolConfig:
    port: str = "/dev/ttyUSB1"
    baudrate: int = 115200
    reply_timeout_s: float = 0.05
    retries: int = 2
    #: A tie that has not finished after this long is reported as `timeout`.
    tie_timeout_s: float = 5.0
    #: While a tie runs, ask for the status this often in case `TieDone` was lost.
    status_poll_s: float = 0.25
    timeout_s: float = 1.0
    #: The tool's nominal tie cycle (s): what the tying plans allow for each tie.
    cycle_time_s: float = DEFAULT_TIE_CYCLE_S


class SerialTool(TyingTool):
    def __init__(self, config: SerialToolConfig) -> None:
        if config.retries < 0 or not config.reply_timeout_s > 0 or not config.tie_timeout_s > 0:
            raise DriverConfigError(
                "SerialToolConfig: retries >= 0, reply_timeout_s > 0 and tie_timeout_s > 0"
            )
        self.config = config
        self.link = SerialLink(config.port, config.baudrate, tp.TOOL_MESSAGES, "tool")
        self._connected = False
        # Bumped by every stop(); a tie whose trigger raced a stop aborts its own cycle.
        self._stops = StopCounter()

    def connect(self) -> None:
        self.link.open(write_timeout_s=self.config.timeout_s)
        try:
            self._request(tp.GetStatus(), tp.ToolStatusReport)
        except DriverError:
            self.link.close()
            raise
        self._connected = True

    def close(self) -> None:
        self._connected = False
        self.link.close()

    @property
    def is_connected(self) -> bool:
        return self._connected and self.link.is_open

    def _check(self) -> None:
        if not self._connected:
            raise NotConnected("tool: not connected (call connect() first)")

    def _request(self, message: Message, reply_type: type[M], seq: int | None = None) -> M:
        return self.link.request(
            message,
            reply_type,
            timeout_s=self.config.reply_timeout_s,
            retries=self.config.retries,
            seq=seq,
        )

    @property
    def nominal_cycle_s(self) -> float:
        return self.config.cycle_time_s

    @property
    def stop_generation(self) -> int:
        return self._stops.value

    def tie(
        self, timeout_s: float | None = None, *, stop_generation: int | None = None
    ) -> TieResult:
        generation = self._stops.resolve(stop_generation)
        self._check()
        timeout = self.config.tie_timeout_s if timeout_s is None else timeout_s
        if self._stops.stopped_since(generation):
            # A stop since the caller's last check: never send the trigger. One that lands
            # after this check is caught below, once the trigger is acknowledged.
            log.warning("tool: tie refused, a stop came before the trigger")
            return TieResult(TieStatus.ABORTED, 0.0, "stopped before the trigger")
        seq = self.link.next_seq()
        t0 = time.monotonic()
        try:
            self._request(tp.Tie(), tp.TieAccepted, seq=seq)
        except Refused as err:
            if err.reason == NACK_FAULTED:
                st = self._request(tp.GetStatus(), tp.ToolStatusReport)
                status = _FAULT_RESULTS.get(st.fault, TieStatus.FAULT)
                name = tp.FAULT_NAMES.get(st.fault, f"code {st.fault}")
                return TieResult(status, 0.0, f"tool faulted ({name}) before the tie")
            if err.reason == NACK_BUSY:
                raise DeviceFault("tool is busy with an earlier tie (a timed-out cycle?)") from None
            raise
        if self._stops.stopped_since(generation):
            # stop() ran while the trigger was on its way: its Abort may have reached the
            # tool before the cycle started, so end this cycle too.
            self._abort()
        deadline = t0 + timeout
        next_poll = time.monotonic() + self.config.status_poll_s
        while True:
            now = time.monotonic()
            if now >= deadline:
                log.error("tool: tie seq %d did not finish within %.3g s", seq, timeout)
                return TieResult(
                    TieStatus.TIMEOUT, now - t0, f"no completion within {timeout:.3g} s"
                )
            done = self.link.wait_for(
                lambda f: f.msg_type == tp.TieDone.TYPE and f.seq == seq,
                min(deadline, next_poll) - now,
            )
            if isinstance(done, tp.TieDone):
                return self._result(done.result, done.cycle_ms)
            if time.monotonic() >= next_poll:
                next_poll = time.monotonic() + self.config.status_poll_s
                st = self._request(tp.GetStatus(), tp.ToolStatusReport)
                finished = st.state != tp.STATE_TYING and st.last_tie_seq == seq
                if finished and st.last_result != tp.RESULT_NONE:
                    log.info("tool: TieDone for seq %d lost; outcome read from the status", seq)
                    return self._result(st.last_result, st.last_cycle_ms)

    def _result(self, code: int, cycle_ms: int) -> TieResult:
        status = _RESULTS.get(code, TieStatus.FAULT)
        message = "" if status is TieStatus.OK else f"tool reported {status.value}"
        if status is not TieStatus.OK:
            log.warning("tool: tie ended with %s", status.value)
        return TieResult(status, cycle_ms / 1000.0, message)

    def _abort(self) -> tp.AbortAck:
        return self._request(tp.Abort(), tp.AbortAck)

    def stop(self) -> bool:
        self._stops.bump()
        if not self._connected:
            return False
        try:
            ack = self._abort()
        except DriverError as err:  # never raises: the e-stop path stops the others too
            log.error("tool: stop not confirmed: %s", err)
            return False
        if ack.aborted:
            log.warning("tool: tie cycle aborted by stop")
        return True

    def status(self, timeout_s: float | None = None) -> ToolStatus:
        self._check()
        st = self._request(tp.GetStatus(), tp.ToolStatusReport)
        return ToolStatus(
            connected=True,
            ready=st.state == tp.STATE_IDLE,
            busy=st.state == tp.STATE_TYING,
            wire_ok=bool(st.wire_ok),
            fault=tp.FAULT_NAMES.get(st.fault) if st.fault else None,
            ties_done=st.ties_done,
        )

    def clear_fault(self) -> None:
        self._check()
        ack = self._request(tp.ClearFault(), tp.ClearFaultAck)
        if ack.fault:
            log.warning("tool: fault %s persists after clear", tp.FAULT_NAMES.get(ack.fault))
