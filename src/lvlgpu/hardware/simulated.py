"""A simulated GRBL 1.1 head: a state machine and the pyserial URL ``sim://``.

:class:`GrblMachine` answers bytes as GRBL 1.1 does (banner on soft reset, ``ok`` /
``error:N`` per line, ``?`` status reports, ``ALARM:N``), keeps the machine state (X position
in degrees, Idle/Run with a simulated move time, Alarm, laser) and can be told to fail:
go silent, answer an error or raise an alarm at the n-th move. :class:`SimSerial` wraps it as a
pyserial port, so ``serial.serial_for_url("sim://")`` (and ``lvlgpu acquire --port sim://``)
works anywhere.

URL options (query string): ``sim://?move_time=0.01&silent_after=5&error_at=3&alarm_at=4``
- move_time: seconds per 360 degrees of simulated motion (default 0.05; 0 = instant);
- silent_after: stop answering after this many moves have been accepted;
- error_at / alarm_at: answer ``error:9`` / ``ALARM:1`` to the n-th move (counting from 1);
- alarm_on_start: start in Alarm state (as GRBL with homing enabled does), needing ``$X``.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlparse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

BANNER = "Grbl 1.1h ['$' for help]"

_WORD_RE = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


@dataclass
class Faults:
    """What the simulated controller does wrong (counts are of accepted moves, from 1)."""

    silent_after: int | None = None
    error_at: int | None = None
    error_code: int = 9
    alarm_at: int | None = None
    alarm_code: int = 1


@dataclass
class GrblMachine:
    """GRBL 1.1's serial behaviour, enough for a rotary head.

    Feed bytes with :meth:`receive`; answers accumulate and are taken with :meth:`take_output`.
    Time comes from ``clock`` (monotonic seconds), so motion is simulated, not slept.

    Attributes:
        x: work position of X, degrees (commanded moves interpolate over the move time).
        laser: True between M3/M4 and M5 (reset and alarms switch it off, as GRBL does).
        lines: every line received, in order (for tests: which commands arrived).
        events: (what, value) pairs in order: ("line", text), ("laser", bool), ("reset", None).
    """

    move_time_per_turn_s: float = 0.05
    alarm_on_start: bool = False
    faults: Faults = field(default_factory=Faults)
    clock: object = time.monotonic
    x: float = 0.0
    laser: bool = False
    state: str = "Idle"
    silent: bool = False
    lines: list = field(default_factory=list)
    events: list = field(default_factory=list)
    moves: int = 0
    feed: float = 0.0
    absolute: bool = True
    _partial: bytearray = field(default_factory=bytearray)
    _out: bytearray = field(default_factory=bytearray)
    _move: tuple | None = None  # (x0, x1, t0, t1)

    def __post_init__(self):
        if self.alarm_on_start:
            self.state = "Alarm"

    # -- output --------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        if not self.silent:
            self._out += (text + "\r\n").encode("ascii")

    def take_output(self) -> bytes:
        data = bytes(self._out)
        self._out.clear()
        return data

    # -- motion --------------------------------------------------------------------------------
    def _update(self) -> None:
        if self._move is None:
            return
        x0, x1, t0, t1 = self._move
        now = self.clock()
        if now >= t1:
            self.x = x1
            self._move = None
            if self.state == "Run":
                self.state = "Idle"
        else:
            self.x = x0 + (x1 - x0) * (now - t0) / (t1 - t0)

    def status_line(self) -> str:
        self._update()
        feed = self.feed if self.state == "Run" else 0
        spindle = 1000 if self.laser else 0
        return f"<{self.state}|MPos:{self.x:.3f},0.000,0.000|Bf:15,128|FS:{feed:g},{spindle}>"

    # -- input ---------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        """Process bytes from the host (real-time bytes act at once, lines at their newline)."""
        for b in data:
            if b == 0x18:
                self._reset()
            elif b == ord("?"):
                if not self.silent:
                    self._say(self.status_line())
            elif b in (ord("!"), ord("~")):
                continue
            elif b in (0x0A, 0x0D):
                if b == 0x0A or self._partial:
                    line = self._partial.decode("ascii", errors="replace")
                    self._partial.clear()
                    self._line(line)
            else:
                self._partial.append(b)

    def _reset(self) -> None:
        self._update()
        self.events.append(("reset", None))
        self._partial.clear()
        if self._move is not None:  # reset during motion loses position: ALARM:3 on GRBL
            self._move = None
            self.state = "Alarm"
        elif self.alarm_on_start:
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self._set_laser(False)
        self._say("")
        self._say(BANNER)
        if self.state == "Alarm":
            self._say("[MSG:'$H'|'$X' to unlock]")

    def _set_laser(self, on: bool) -> None:
        if on != self.laser:
            self.events.append(("laser", on))
        self.laser = on

    def _line(self, line: str) -> None:
        text = line.strip()
        self.lines.append(text)
        self.events.append(("line", text))
        if self.silent:
            return
        if not text:
            self._say("ok")
            return
        upper = text.upper().replace(" ", "")
        if upper == "$X":
            self.state = "Idle"
            self.alarm_on_start = False
            self._say("[MSG:Caution: Unlocked]")
            self._say("ok")
            return
        if upper.startswith("$"):
            self._say("ok")
            return
        if self.state == "Alarm":
            self._say("error:9")
            return
        words = _WORD_RE.findall(upper)
        if not words or "".join(f"{a}{b}" for a, b in words) != re.sub(r"[^A-Z0-9.+-]", "", upper):
            self._say("error:1" if not words else "error:20")
            return
        self._gcode(words)

    def _gcode(self, words: list) -> None:
        values = {}
        motion = None
        for letter, num in words:
            v = float(num)
            if letter == "G":
                if v in (0, 1):
                    motion = int(v)
                elif v == 90:
                    self.absolute = True
                elif v == 91:
                    self.absolute = False
                elif v in (4, 21, 54, 94):
                    pass
                else:
                    self._say("error:20")
                    return
            elif letter == "M":
                if v in (3, 4):
                    self._set_laser(True)
                elif v == 5:
                    self._set_laser(False)
                else:
                    self._say("error:20")
                    return
            else:
                values[letter] = v
        if "F" in values:
            self.feed = values["F"]
        if "X" in values:
            if motion is None:
                motion = 1
            if motion == 1 and self.feed <= 0:
                self._say("error:22")
                return
            self.moves += 1
            f = self.faults
            if f.error_at is not None and self.moves == f.error_at:
                self._say(f"error:{f.error_code}")
                return
            if f.alarm_at is not None and self.moves == f.alarm_at:
                self.state = "Alarm"
                self._move = None
                self._set_laser(False)
                self._say("ok")
                self._say(f"ALARM:{f.alarm_code}")
                self._say("[MSG:Reset to continue]")
                return
            self._update()
            target = values["X"] if self.absolute else self.x + values["X"]
            duration = abs(target - self.x) / 360.0 * self.move_time_per_turn_s
            now = self.clock()
            if duration > 0:
                self._move = (self.x, target, now, now + duration)
                self.state = "Run"
            else:
                self.x = target
            self._say("ok")
            if f.silent_after is not None and self.moves >= f.silent_after:
                self.silent = True
            return
        self._say("ok")


class SimSerial(SerialBase):
    """A pyserial port on a :class:`GrblMachine` (``serial_for_url("sim://?...")``).

    Reads wait (with the port's timeout) on a condition until the machine has answered; a
    silent machine makes reads time out as a dead controller would.
    """

    def __init__(self, *args, machine: GrblMachine | None = None, **kwargs):
        self.machine = machine
        self._cond = threading.Condition()
        super().__init__(*args, **kwargs)

    def open(self):
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.machine is None:
            self.machine = machine_from_url(self._port)
        self.is_open = True

    def close(self):
        self.is_open = False

    def _reconfigure_port(self):
        pass

    def from_url(self, url):
        return machine_from_url(url)

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        with self._cond:
            return len(self.machine._out)

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._cond:
            while not self.machine._out:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return b""
                self._cond.wait(remaining)
            data = bytes(self.machine._out[:size])
            del self.machine._out[:size]
            return data

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        data = bytes(data)
        with self._cond:
            self.machine.receive(data)
            self._cond.notify_all()
        return len(data)

    def flush(self):
        pass

    def reset_input_buffer(self):
        with self._cond:
            self.machine._out.clear()

    def reset_output_buffer(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_break_state(self):
        pass


def machine_from_url(url: str) -> GrblMachine:
    """Build the machine a ``sim://?option=value&...`` URL asks for (options in the module doc)."""
    parts = urlparse(url)
    if parts.scheme != "sim":
        raise SerialException(f"expected a URL starting with sim://, got {url!r}")
    try:
        opts = {k: v[-1] for k, v in parse_qs(parts.query, strict_parsing=bool(parts.query)).items()}
    except ValueError:
        raise SerialException(f"bad options in {url!r} (expected sim://?key=value&...)") from None
    known = {"move_time", "silent_after", "error_at", "error_code", "alarm_at", "alarm_code",
             "alarm_on_start"}
    unknown = set(opts) - known
    if unknown:
        raise SerialException(f"unknown sim:// option(s) {', '.join(sorted(unknown))} "
                              f"(known: {', '.join(sorted(known))})")
    try:
        faults = Faults(
            silent_after=int(opts["silent_after"]) if "silent_after" in opts else None,
            error_at=int(opts["error_at"]) if "error_at" in opts else None,
            error_code=int(opts.get("error_code", 9)),
            alarm_at=int(opts["alarm_at"]) if "alarm_at" in opts else None,
            alarm_code=int(opts.get("alarm_code", 1)))
        move_time = float(opts.get("move_time", 0.05))
    except ValueError as exc:
        raise SerialException(f"bad value in {url!r}: {exc}") from None
    start_alarm = opts.get("alarm_on_start", "0").lower() in ("1", "true", "yes")
    return GrblMachine(move_time_per_turn_s=move_time, alarm_on_start=start_alarm, faults=faults)


def open_sim(url: str = "sim://", **kwargs) -> SimSerial:
    """Open a simulated port (as ``serial.serial_for_url`` does for ``sim://``)."""
    return SimSerial(url, **kwargs)


__all__ = ["BANNER", "Faults", "GrblMachine", "SimSerial", "machine_from_url", "open_sim"]
