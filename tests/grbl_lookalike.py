"""A GRBL 1.1 look-alike on a pseudo-terminal, for tests of the driver through a real tty.

Written apart from lvlgpu.hardware.simulated on purpose: the driver is checked against a second,
independent reading of GRBL's protocol, through the kernel's tty layer (os.openpty), as a USB
serial adapter would present it. A thread answers on the master side; the driver opens the
slave path. Motion is counted in status polls, not in time, so tests need no sleeps: a move
reports ``Run`` for ``run_polls`` queries and then ``Idle``. Status reports use ``WPos`` (GRBL
with $10=0) with an ``Ov``/``Pn`` field now and then, unlike the simulated head's ``MPos``.
"""

from __future__ import annotations

import os
import re
import select
import threading
import tty


class PtyGrbl:
    """A GRBL 1.1 speaker on a pty.

    Args:
        run_polls: status queries that report Run after each move.
        silent_after_moves: stop answering anything after this many moves were accepted.
        error_at_move: answer ``error:9`` to this move (counting from 1).
        alarm_at_move: answer ``ok`` then ``ALARM:1`` to this move, and lock G-code (error:9).
        start_in_alarm: report Alarm after reset until ``$X``.
    """

    def __init__(self, *, run_polls: int = 2, silent_after_moves: int | None = None,
                 error_at_move: int | None = None, alarm_at_move: int | None = None,
                 start_in_alarm: bool = False):
        self.run_polls = run_polls
        self.silent_after_moves = silent_after_moves
        self.error_at_move = error_at_move
        self.alarm_at_move = alarm_at_move
        self.alarm = start_in_alarm
        self.x = 0.0
        self.laser = False
        self.moves = 0
        self.silent = False
        self.lines: list[str] = []
        self.events: list[tuple] = []  # ("line", text) / ("laser", bool) / ("reset",) / ("status",)
        self._running_polls = 0
        self._buf = b""
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name="pty-grbl", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        os.close(self._master)
        os.close(self._slave)

    def wait_for(self, predicate, timeout: float = 5.0) -> bool:
        """Wait (on a condition, not a sleep) until ``predicate(self)`` is true."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self), timeout)

    def _send(self, text: str) -> None:
        if not self.silent:
            os.write(self._master, text.encode("ascii") + b"\r\n")

    def _serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            with self._cond:
                for byte in data:
                    self._byte(byte)
                self._cond.notify_all()

    def _byte(self, byte: int) -> None:
        if byte == 0x18:
            self.events.append(("reset",))
            self._buf = b""
            self.laser = False
            self._running_polls = 0
            self._send("")
            self._send("Grbl 1.1f ['$' for help]")
            if self.alarm:
                self._send("[MSG:'$H'|'$X' to unlock]")
        elif byte == ord("?"):
            self.events.append(("status",))
            if self._running_polls > 0:
                self._running_polls -= 1
                state = "Run"
            else:
                state = "Alarm" if self.alarm else "Idle"
            extra = "|Ov:100,100,100" if state == "Run" else "|Pn:Z"
            self._send(f"<{state}|WPos:{self.x:.3f},0.000,0.000|FS:0,{1000 if self.laser else 0}{extra}>")
        elif byte == ord("\n"):
            line, self._buf = self._buf.decode().strip(), b""
            self._line(line)
        elif byte != ord("\r"):
            self._buf += bytes([byte])

    def _line(self, line: str) -> None:
        self.lines.append(line)
        self.events.append(("line", line))
        if self.silent:
            return
        compact = line.upper().replace(" ", "")
        if compact == "$X":
            self.alarm = False
            self._send("[MSG:Caution: Unlocked]")
            self._send("ok")
            return
        if compact and self.alarm:
            self._send("error:9")
            return
        m = re.search(r"X([-+]?\d*\.?\d+)", compact)
        if m and compact.startswith("G90"):
            self.moves += 1
            if self.moves == self.error_at_move:
                self._send("error:9")
                return
            if self.moves == self.alarm_at_move:
                self.alarm = True
                self.laser = False
                self._send("ok")
                self._send("ALARM:1")
                return
            self.x = float(m.group(1))
            self._running_polls = self.run_polls
            self._send("ok")
            if self.silent_after_moves is not None and self.moves >= self.silent_after_moves:
                self.silent = True
            return
        if compact.startswith("M3"):
            self.laser = True
            self.events.append(("laser", True))
        elif compact.startswith("M5"):
            self.laser = False
            self.events.append(("laser", False))
        self._send("ok")
