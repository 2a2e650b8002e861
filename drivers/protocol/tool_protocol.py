"""Messages of the tying-tool controller protocol (see docs/protocols.md).

A tie is a trigger (`Tie`, acknowledged at once by `TieAccepted`) followed by `TieDone`
with the trigger's SEQ when the cycle ends. The tool treats a repeated `Tie` with the SEQ
of the tie in progress (or just finished) as a retry and re-acknowledges it without
starting a second tie, so a lost acknowledgement never ties a crossing twice. If `TieDone`
is lost, `Status` reports the SEQ and result of the last tie. `Abort` (with its own SEQ)
ends a cycle in progress at once: the tool answers `AbortAck` and sends the pending
`TieDone` (trigger's SEQ) with `RESULT_ABORTED`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from drivers.protocol.messages import Message, Nack, make_table

STATE_IDLE = 0
STATE_TYING = 1
STATE_FAULTED = 2

FAULT_NONE = 0
FAULT_JAM = 1
FAULT_NO_WIRE = 2
FAULT_OVERCURRENT = 3
FAULT_OVERTEMP = 4
FAULT_NAMES = {
    FAULT_JAM: "jam",
    FAULT_NO_WIRE: "no_wire",
    FAULT_OVERCURRENT: "overcurrent",
    FAULT_OVERTEMP: "overtemp",
}

RESULT_OK = 0
RESULT_JAM = 1
RESULT_NO_WIRE = 2
RESULT_FAULT = 3
RESULT_ABORTED = 4
RESULT_NONE = 0xFF


@dataclass(frozen=True)
class Tie(Message):
    TYPE: ClassVar[int] = 0x11


@dataclass(frozen=True)
class GetStatus(Message):
    TYPE: ClassVar[int] = 0x12


@dataclass(frozen=True)
class ClearFault(Message):
    TYPE: ClassVar[int] = 0x13


@dataclass(frozen=True)
class Abort(Message):
    """Stop the tie cycle in progress (e-stop); harmless when idle."""

    TYPE: ClassVar[int] = 0x14


@dataclass(frozen=True)
class TieAccepted(Message):
    TYPE: ClassVar[int] = 0x91


@dataclass(frozen=True)
class TieDone(Message):
    """Sent unprompted when a tie cycle ends; SEQ is the trigger's SEQ."""

    TYPE: ClassVar[int] = 0x92
    FORMAT: ClassVar[str] = "BI"
    result: int
    cycle_ms: int


@dataclass(frozen=True)
class ToolStatusReport(Message):
    TYPE: ClassVar[int] = 0x93
    FORMAT: ClassVar[str] = "BBBBBII"
    state: int
    fault: int
    wire_ok: int
    last_tie_seq: int
    last_result: int
    last_cycle_ms: int
    ties_done: int


@dataclass(frozen=True)
class ClearFaultAck(Message):
    TYPE: ClassVar[int] = 0x94
    FORMAT: ClassVar[str] = "B"
    fault: int


@dataclass(frozen=True)
class AbortAck(Message):
    """`aborted` is 1 when a cycle was running and has been stopped, 0 when idle."""

    TYPE: ClassVar[int] = 0x95
    FORMAT: ClassVar[str] = "B"
    aborted: int


TOOL_MESSAGES = make_table(
    Tie,
    GetStatus,
    ClearFault,
    Abort,
    TieAccepted,
    TieDone,
    ToolStatusReport,
    ClearFaultAck,
    AbortAck,
    Nack,
)
