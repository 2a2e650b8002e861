"""Running the emulator as a process (`serve`, `main`), and driving it from tests
(`URSimProcess` starts one as a child, `URSimControl` talks to its control port)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from drivers.sim.ursim.config import URSimConfig
from drivers.sim.ursim.controller import URControllerEmulator
from drivers.sim.ursim.rtde import close_socket
from drivers.ur.constants import UR_DASHBOARD_PORT, UR_RTDE_PORT, UR_SCRIPT_PORT

#: The command line's description (the package's first docstring line).
DESCRIPTION = (
    "Emulator of a Universal Robots e-Series controller, good enough for the real ur_rtde library."
)


def serve(
    config: URSimConfig,
    ready: Callable[[dict[str, Any]], None] | None = None,
    exit_with_parent: bool = False,
) -> None:
    """Run the emulator until SIGINT/SIGTERM, a control `shutdown` or (optionally) its parent
    process going away: a test run that crashes must not leave emulators holding ports."""
    emu = URControllerEmulator(config).start()
    if exit_with_parent:
        parent = os.getppid()

        def watch_parent() -> None:
            while not emu.wait_stop(0.5):
                if os.getppid() != parent:
                    emu.stop()

        threading.Thread(target=watch_parent, daemon=True).start()
    info = {
        "host": config.host,
        "rtde_port": config.rtde_port,
        "dashboard_port": config.dashboard_port,
        "script_port": config.script_port,
        "control_port": emu.control_port,
        "pid": os.getpid(),
    }
    if ready is not None:
        ready(info)

    def on_signal(signum: int, frame: object) -> None:
        emu.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    emu.wait()


def print_ready(info: dict[str, Any]) -> None:
    # The ready line is how a parent process learns the control port (see `URSimProcess`).
    print("URSIM_READY " + json.dumps(info), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ursim", description=DESCRIPTION)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--rtde-port", type=int, default=UR_RTDE_PORT)
    p.add_argument("--dashboard-port", type=int, default=UR_DASHBOARD_PORT)
    p.add_argument("--script-port", type=int, default=UR_SCRIPT_PORT)
    p.add_argument("--control-port", type=int, default=0)
    p.add_argument("--pstop-unlock-delay-s", type=float, default=5.0)
    p.add_argument("--verbose", action="store_true")
    p.add_argument("--exit-with-parent", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="ursim %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    config = URSimConfig(
        host=args.host,
        rtde_port=args.rtde_port,
        dashboard_port=args.dashboard_port,
        script_port=args.script_port,
        control_port=args.control_port,
        pstop_unlock_delay_s=args.pstop_unlock_delay_s,
    )
    serve(config, print_ready, exit_with_parent=args.exit_with_parent)
    return 0


class URSimControl:
    """Client of the emulator's control port; every call is bounded by `timeout_s`."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._file = self._sock.makefile("rb")

    def call(self, cmd: str, **kwargs: Any) -> dict[str, Any]:
        self._sock.sendall(json.dumps({"cmd": cmd, **kwargs}).encode() + b"\n")
        line = self._file.readline()
        if not line:
            raise ConnectionError("ursim control port closed")
        reply: dict[str, Any] = json.loads(line)
        if not reply.get("ok"):
            raise RuntimeError(f"ursim control {cmd!r}: {reply.get('error')}")
        return reply

    def wait_setpoints(self, n: int, timeout_s: float = 10.0) -> int:
        """Block until the emulator has recorded `n` servoj setpoints (since the last
        `clear_setpoints`); returns the count. Raises TimeoutError if it did not within
        `timeout_s` (a bound against hangs, not a timing check)."""
        previous = self._sock.gettimeout()
        self._sock.settimeout(timeout_s + 2.0)
        try:
            reply = self.call("wait_setpoints", n=n, timeout_s=timeout_s)
        finally:
            self._sock.settimeout(previous)
        if not reply["reached"]:
            raise TimeoutError(
                f"ursim: {reply['n_setpoints']} of {n} servoj setpoints within {timeout_s} s"
            )
        return int(reply["n_setpoints"])

    def close(self) -> None:
        self._file.close()
        close_socket(self._sock)


class URSimProcess:
    """The emulator in a child process, started and waited for with bounded waits."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        pstop_unlock_delay_s: float = 0.0,
        startup_timeout_s: float = 10.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.host = host
        cmd = [
            sys.executable,
            "-m",
            "drivers.sim.ursim",
            "--host",
            host,
            "--pstop-unlock-delay-s",
            str(pstop_unlock_delay_s),
            "--exit-with-parent",
            *extra_args,
        ]
        # stderr goes to a file: a pipe nobody reads would fill up and stall the emulator.
        self.log_file = tempfile.NamedTemporaryFile(prefix="ursim-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self.log_file, start_new_session=True
        )
        self.info = self._wait_ready(startup_timeout_s)
        self.control = URSimControl(host, int(self.info["control_port"]))

    def _wait_ready(self, timeout_s: float) -> dict[str, Any]:
        stdout = self.proc.stdout
        if stdout is None:  # Popen(stdout=PIPE) always sets it
            raise RuntimeError("ursim: the child process has no stdout pipe")
        deadline = time.monotonic() + timeout_s
        buf = b""
        fd = stdout.fileno()
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
                for line in buf.split(b"\n"):
                    if line.startswith(b"URSIM_READY "):
                        info: dict[str, Any] = json.loads(line[len(b"URSIM_READY ") :])
                        return info
            if self.proc.poll() is not None:
                break
        err = self._stderr_tail()
        self.kill()
        raise RuntimeError(f"ursim did not start within {timeout_s} s: {err}")

    def log_text(self) -> str:
        """What the emulator logged so far (its stderr)."""
        with open(self.log_file.name, "rb") as f:
            return f.read().decode("utf-8", "replace")

    def _stderr_tail(self) -> str:
        return self.log_text()[-2000:]

    def kill(self) -> None:
        """SIGKILL: the controller vanishes without closing anything cleanly."""
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        try:
            self.control.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log_file.close()
        os.unlink(self.log_file.name)
