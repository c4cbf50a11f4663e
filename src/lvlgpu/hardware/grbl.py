"""The rotary head over GRBL 1.1: reply parsing (pure functions) and a serial driver.

The head's rotation axis is GRBL's X axis, in degrees ($100 = steps per degree). The driver
speaks GRBL's simple send-response protocol: one line out, wait for ``ok`` / ``error:N``; ``?`` is
a real-time query answered with a status report ``<State|MPos:x,y,z|...>``; ``ALARM:N`` may come
at any time. Every read has a deadline on the monotonic clock, so a silent controller raises
:class:`GrblTimeout` instead of hanging. The laser is switched off on every exit path that can
still reach the controller (see :meth:`GrblHead.__exit__`).

The link is opened with ``serial.serial_for_url``, so a device path, ``loop://``, a
pseudo-terminal or the simulated head ``sim://`` (lvlgpu.hardware.simulated) all work.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass, field

from lvlgpu.errors import HardwareError, InputError

log = logging.getLogger(__name__)

# GRBL 1.1 error and alarm texts (grbl/doc/csv/error_codes_en_US.csv, alarm_codes_en_US.csv).
ERROR_TEXTS = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognized or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle is not enabled via settings",
    6: "minimum step pulse time must be greater than 3 usec",
    7: "EEPROM read failed; reset and restored to default values",
    8: "'$' command cannot be used unless Grbl is IDLE",
    9: "G-code locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "max characters per line exceeded; line was not processed",
    12: "'$' setting value exceeds the maximum step rate supported",
    13: "safety door detected as opened and door state initiated",
    14: "build info or startup line exceeded EEPROM line length limit",
    15: "jog target exceeds machine travel; command ignored",
    16: "jog command with no '=' or contains prohibited g-code",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid g-code command found in block",
    21: "more than one g-code command from same modal group found in block",
    22: "feed rate has not yet been set or is undefined",
    23: "g-code command in block requires an integer value",
    24: "two g-code commands that both require the use of the XYZ axis words were detected",
    25: "a g-code word was repeated in the block",
    26: "a g-code command requires XYZ axis words in the block, but none were detected",
    27: "N line number value is not within the valid range of 1 - 9,999,999",
    28: "a g-code command is missing some required P or L value words",
    29: "Grbl supports six work coordinate systems G54-G59 only",
    30: "G53 requires either a G0 seek or G1 feed motion mode to be active",
    31: "there are unused axis words in the block and G80 motion mode cancel is active",
    33: "the motion command has an invalid target",
    36: "there are unused, leftover g-code words that aren't used by any command in the block",
    38: "tool number greater than max supported value",
}

ALARM_TEXTS = {
    1: "hard limit triggered; machine position is likely lost, re-homing is highly recommended",
    2: "G-code motion target exceeds machine travel (soft limit); machine position retained",
    3: "reset while in motion; position is likely lost, re-homing is highly recommended",
    4: "probe fail: the probe is not in the expected initial state",
    5: "probe fail: the probe did not contact the workpiece",
    6: "homing fail: reset during active homing cycle",
    7: "homing fail: safety door was opened during active homing cycle",
    8: "homing fail: cycle failed to clear limit switch when pulling off",
    9: "homing fail: could not find limit switch within search distance",
}

STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")


@dataclass(frozen=True)
class StatusReport:
    """A parsed GRBL 1.1 status report ``<State|MPos:...|FS:...|...>``.

    Attributes:
        state: "Idle", "Run", "Hold", "Alarm", ... (the part before any ':').
        substate: the number after the state (``Hold:0``), or None.
        mpos: machine position (x, y, z, ...) where reported, in degrees for X.
        wpos: work position where reported.
        wco: work coordinate offset where reported (GRBL sends it every few reports).
        feed: current feed rate (FS or F field), or None.
        spindle: current spindle speed (S of FS), or None.
        buffer: (planner blocks free, serial bytes free) of the Bf field, or None.
        fields: every field by name, raw text (Pn, Ov, A, Ln, ...).
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    buffer: tuple[int, int] | None = None
    fields: dict = field(default_factory=dict, compare=False)

    def work_x(self, wco: tuple[float, ...] | None = None) -> float | None:
        """X in work coordinates: WPos, else MPos - WCO (this report's, else ``wco``), else MPos."""
        if self.wpos is not None:
            return self.wpos[0]
        if self.mpos is None:
            return None
        offset = self.wco if self.wco is not None else wco
        return self.mpos[0] - (offset[0] if offset is not None else 0.0)


@dataclass(frozen=True)
class Reply:
    """One line from the controller, classified.

    kind is one of "ok", "error", "alarm", "status", "banner", "message" (``[MSG:...]`` and
    other ``[...]`` feedback), "setting" (``$N=V``), "empty", "other". code is N of error:N /
    ALARM:N; text is the meaning of the code (or the message); status is set for "status".
    """

    kind: str
    line: str
    code: int | None = None
    text: str = ""
    status: StatusReport | None = None


def _numbers(text: str, key: str, line: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"bad {key} field in status report {line!r}") from None


def parse_status(line: str) -> StatusReport:
    """Parse a GRBL 1.1 status report.

    Args:
        line: e.g. ``"<Run|MPos:12.500,0.000,0.000|Bf:15,128|FS:500,0>"`` (surrounding
            whitespace allowed).

    Returns:
        The StatusReport.

    Raises:
        ValueError: ``line`` is not a well-formed status report.
    """
    s = line.strip()
    if not (s.startswith("<") and s.endswith(">")) or len(s) < 3:
        raise ValueError(f"not a status report: {line!r}")
    parts = s[1:-1].split("|")
    head = parts[0]
    state, _, sub = head.partition(":")
    if not state:
        raise ValueError(f"status report without a state: {line!r}")
    substate = None
    if sub:
        try:
            substate = int(sub)
        except ValueError:
            raise ValueError(f"bad sub-state in status report {line!r}") from None
    values: dict = {}
    raw: dict = {}
    for part in parts[1:]:
        key, sep, text = part.partition(":")
        if not sep:
            raise ValueError(f"bad field {part!r} in status report {line!r}")
        raw[key] = text
        if key in ("MPos", "WPos", "WCO"):
            values[key] = _numbers(text, key, line)
        elif key == "FS":
            nums = _numbers(text, key, line)
            if len(nums) != 2:
                raise ValueError(f"bad FS field in status report {line!r}")
            values["feed"], values["spindle"] = nums
        elif key == "F":
            values["feed"] = _numbers(text, key, line)[0]
        elif key == "Bf":
            nums = _numbers(text, key, line)
            if len(nums) != 2:
                raise ValueError(f"bad Bf field in status report {line!r}")
            values["buffer"] = (int(nums[0]), int(nums[1]))
    return StatusReport(state=state, substate=substate, mpos=values.get("MPos"),
                        wpos=values.get("WPos"), wco=values.get("WCO"), feed=values.get("feed"),
                        spindle=values.get("spindle"), buffer=values.get("buffer"), fields=raw)


_ERROR_RE = re.compile(r"^error:\s*(\d+)$", re.IGNORECASE)
_ALARM_RE = re.compile(r"^ALARM:\s*(\d+)$", re.IGNORECASE)


def parse_reply(line: str) -> Reply:
    """Classify one line from the controller (pure; never raises on odd lines: kind "other").

    Examples:
        ``parse_reply("ok").kind == "ok"``; ``parse_reply("error:9").code == 9``;
        ``parse_reply("ALARM:1").kind == "alarm"``; ``parse_reply("Grbl 1.1h ['$' for help]")``
        is a "banner".
    """
    s = line.strip()
    if not s:
        return Reply("empty", s)
    if s == "ok":
        return Reply("ok", s)
    m = _ERROR_RE.match(s)
    if m:
        code = int(m.group(1))
        return Reply("error", s, code, ERROR_TEXTS.get(code, "unknown error code"))
    m = _ALARM_RE.match(s)
    if m:
        code = int(m.group(1))
        return Reply("alarm", s, code, ALARM_TEXTS.get(code, "unknown alarm code"))
    if s.startswith("<") and s.endswith(">"):
        try:
            return Reply("status", s, status=parse_status(s))
        except ValueError:
            return Reply("other", s)
    if s.startswith("Grbl "):
        return Reply("banner", s, text=s)
    if s.startswith("[") and s.endswith("]"):
        inner = s[1:-1]
        return Reply("message", s, text=inner[4:] if inner.startswith("MSG:") else inner)
    if s.startswith("$") and "=" in s:
        return Reply("setting", s, text=s)
    return Reply("other", s, text=s)


def banner_version(line: str) -> str | None:
    """The version in a banner ``Grbl 1.1h ['$' for help]`` ("1.1h"), or None."""
    m = re.match(r"^Grbl\s+(\S+)", line.strip())
    return m.group(1) if m else None


def describe(reply: Reply) -> str:
    """The controller's message for an error or alarm reply: ``error:9 (G-code locked out ...)``."""
    return f"{reply.line} ({reply.text})" if reply.text else reply.line


# ----------------------------------------------------------------------------------------------
# Errors


class GrblError(HardwareError):
    """The controller answered ``error:N`` to a command."""

    def __init__(self, message: str, *, code: int | None = None):
        super().__init__(message)
        self.code = code


class GrblAlarm(HardwareError):
    """The controller reported ``ALARM:N`` (or an Alarm state that could not be cleared)."""

    def __init__(self, message: str, *, code: int | None = None):
        super().__init__(message)
        self.code = code


class GrblTimeout(HardwareError):
    """The controller did not answer within the timeout."""


# ----------------------------------------------------------------------------------------------
# Commands


@dataclass(frozen=True)
class GrblCommands:
    """The command strings the driver sends; every one can be changed for other firmware.

    ``move`` is formatted with ``angle`` (degrees, work coordinates) and ``feed`` (degrees per
    minute). ``reset`` is sent as a single real-time byte (GRBL: Ctrl-X, 0x18); ``status`` as
    the real-time query byte(s) without a newline.
    """

    move: str = "G90 G1 X{angle:.4f} F{feed:g}"
    laser_on: str = "M3 S1000"
    laser_off: str = "M5"
    unlock: str = "$X"
    status: str = "?"
    reset: str = "\x18"
    wake: str = "\r\n\r\n"

    def __post_init__(self):
        try:
            self.move.format(angle=1.0, feed=100.0)
        except (KeyError, IndexError, ValueError) as exc:
            raise InputError(f"move command must use {{angle}} and {{feed}}, got {self.move!r} ({exc})",
                             key="--move-cmd") from None
        for name in ("move", "laser_on", "laser_off", "status"):
            if not getattr(self, name).strip():
                raise InputError("must not be empty", key=f"--{name.replace('_', '-')}-cmd")

    def move_line(self, angle_deg: float, feed: float) -> str:
        return self.move.format(angle=angle_deg, feed=feed)


_POLL_READ_S = 0.02  # one serial read waits at most this long; deadlines are checked between


def _serial_module():
    import serial

    # sim:// is served by lvlgpu.hardware.protocol_sim (pyserial looks handlers up by package).
    if "lvlgpu.hardware" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("lvlgpu.hardware")
    return serial


class GrblHead:
    """A GRBL 1.1 controller turning the rotary head (X axis in degrees).

    Use as a context manager: leaving the block (normally, on an error or on Ctrl-C) switches
    the laser off and closes the port.

    Args:
        url: serial device (``/dev/ttyUSB0``, ``COM3``), pyserial URL (``loop://``,
            ``socket://host:port``) or ``sim://`` (the simulated head).
        baudrate: link speed (GRBL's default 115200).
        timeout: seconds to wait for any single answer (``ok``, a status report).
        commands: the command strings (GrblCommands).
        boot_timeout: seconds to wait for the banner after opening (an Arduino resets when the
            port opens and needs ~2 s in its boot loader); default max(timeout, 3).
        poll_s: interval between ``?`` queries while a move runs.
        unlock: send ``$X`` when the controller reports Alarm at connection (GRBL with homing
            enabled starts locked); otherwise an Alarm at connection is an error.
    """

    def __init__(self, url: str, *, baudrate: int = 115200, timeout: float = 5.0,
                 commands: GrblCommands | None = None, boot_timeout: float | None = None,
                 poll_s: float = 0.02, unlock: bool = True):
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise InputError(f"must be a positive whole number, got {baudrate!r}", key="--baud")
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
            raise InputError(f"must be > 0 seconds, got {timeout!r}", key="--timeout")
        if not (isinstance(poll_s, (int, float)) and poll_s >= 0):
            raise ValueError(f"poll_s must be >= 0, got {poll_s!r}")
        self.url = url
        self.baudrate = baudrate
        self.timeout = float(timeout)
        self.commands = commands or GrblCommands()
        self.boot_timeout = max(self.timeout, 3.0) if boot_timeout is None else float(boot_timeout)
        self.poll_s = float(poll_s)
        self.unlock_on_alarm = unlock
        self.version: str | None = None
        self.laser_is_on = False
        self.last_status: StatusReport | None = None
        self._wco: tuple[float, ...] | None = None
        self._buf = bytearray()
        self._ser = None

    # -- link ----------------------------------------------------------------------------------
    def open(self) -> "GrblHead":
        """Open the port, wake and soft-reset the controller, read its banner, unlock if needed."""
        serial = _serial_module()
        try:
            self._ser = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=_POLL_READ_S,
                                              write_timeout=self.timeout)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise HardwareError(f"cannot open serial port {self.url!r}: {exc}") from None
        try:
            self._connect()
        except BaseException:
            self._close_port()
            raise
        return self

    def _connect(self) -> None:
        self._write(self.commands.wake.encode())
        self._write(self.commands.reset.encode())
        deadline = time.monotonic() + self.boot_timeout
        while True:
            line = self._readline(deadline, waiting_for="the 'Grbl 1.1' banner after a soft reset")
            reply = parse_reply(line)
            if reply.kind == "banner":
                self.version = banner_version(line)
                log.debug("controller banner: %s", line)
                break
            log.debug("before banner: %r", line)
        if self.version and not self.version.startswith("1."):
            log.warning("controller says %r; lvlgpu speaks GRBL 1.1", line)
        status = self.status()
        if status.state == "Alarm":
            if not self.unlock_on_alarm:
                raise GrblAlarm(f"controller at {self.url} is in Alarm state (unlock with $X or home it)")
            log.info("controller is in Alarm state; unlocking with %s", self.commands.unlock)
            self.command(self.commands.unlock)
            status = self.status()
            if status.state == "Alarm":
                raise GrblAlarm(f"controller at {self.url} stays in Alarm state after {self.commands.unlock}")

    def _write(self, data: bytes) -> None:
        import serial

        try:
            self._ser.write(data)
            self._ser.flush()
        except serial.SerialTimeoutException:
            raise GrblTimeout(f"controller at {self.url} does not accept data (write timed out "
                              f"after {self.timeout:g} s)") from None
        except (serial.SerialException, OSError) as exc:
            raise HardwareError(f"serial link to {self.url} failed: {exc}") from None

    def _readline(self, deadline: float, *, waiting_for: str) -> str:
        import serial

        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                raw = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                return raw.decode("ascii", errors="replace").strip("\r")
            if time.monotonic() >= deadline:
                raise GrblTimeout(f"no answer from the controller at {self.url} within "
                                  f"{self.timeout:g} s (waiting for {waiting_for}); is it powered, "
                                  f"connected and set to {self.baudrate} baud?")
            try:
                chunk = self._ser.read(max(1, self._ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise HardwareError(f"serial link to {self.url} failed: {exc}") from None
            if chunk:
                self._buf += chunk

    def _check_async(self, reply: Reply) -> None:
        if reply.kind == "alarm":
            raise GrblAlarm(f"controller reported {describe(reply)}", code=reply.code)
        if reply.kind == "message":
            log.info("controller: %s", reply.text)

    def close(self) -> None:
        """Switch the laser off (best effort) and close the port."""
        if self._ser is None:
            return
        try:
            self.safe_laser_off()
        finally:
            self._close_port()

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:  # closing a dead link must not hide the real error
                log.debug("closing %s: %s", self.url, exc)

    def __enter__(self) -> "GrblHead":
        if self._ser is None:
            self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- protocol ------------------------------------------------------------------------------
    def command(self, line: str, *, timeout: float | None = None) -> list[Reply]:
        """Send one line and wait for ``ok``.

        Returns:
            The replies that came before ``ok`` (settings, messages), in order.

        Raises:
            GrblError: the controller answered ``error:N`` (the message has N and its meaning).
            GrblAlarm: ``ALARM:N`` arrived.
            GrblTimeout: no ``ok`` within the timeout.
        """
        if self._ser is None:
            raise HardwareError(f"serial port {self.url} is not open")
        self._write(line.strip().encode("ascii") + b"\n")
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        got: list[Reply] = []
        while True:
            reply = parse_reply(self._readline(deadline, waiting_for=f"'ok' to {line!r}"))
            if reply.kind == "ok":
                return got
            if reply.kind == "error":
                raise GrblError(f"controller answered {describe(reply)} to {line!r}", code=reply.code)
            self._check_async(reply)
            if reply.kind == "banner":
                raise HardwareError(f"controller at {self.url} reset itself while running {line!r}")
            if reply.kind != "empty":
                got.append(reply)

    def status(self) -> StatusReport:
        """Send the ``?`` query and return the next status report."""
        if self._ser is None:
            raise HardwareError(f"serial port {self.url} is not open")
        self._write(self.commands.status.encode("ascii"))
        deadline = time.monotonic() + self.timeout
        while True:
            reply = parse_reply(self._readline(deadline, waiting_for="a status report to '?'"))
            if reply.kind == "status":
                st = reply.status
                if st.wco is not None:
                    self._wco = st.wco
                self.last_status = st
                return st
            self._check_async(reply)
            if reply.kind not in ("ok", "empty", "message"):
                log.debug("ignored while waiting for status: %r", reply.line)

    def position_deg(self, status: StatusReport | None = None) -> float | None:
        """The head angle in work coordinates from a status report (the last one by default)."""
        st = status or self.last_status
        return None if st is None else st.work_x(self._wco)

    def move_to(self, angle_deg: float, *, feed: float, tolerance_deg: float = 0.05,
                move_timeout: float | None = None) -> StatusReport:
        """Move the head to an absolute angle and wait until the controller reports Idle.

        Args:
            angle_deg: target, degrees in work coordinates.
            feed: degrees per minute.
            tolerance_deg: the move counts as done when Idle and within this of the target
                (or Idle after it was seen running, or Idle on three polls in a row).
            move_timeout: seconds for the whole move; default the move's nominal time x 3
                plus the timeout.

        Returns:
            The final (Idle) status report.
        """
        if not (isinstance(feed, (int, float)) and math.isfinite(feed) and feed > 0):
            raise InputError(f"must be > 0 degrees per minute, got {feed!r}", key="--feed")
        start = self.position_deg()
        distance = abs(angle_deg - start) if start is not None else 360.0
        nominal = 60.0 * distance / feed
        limit = 3.0 * nominal + self.timeout if move_timeout is None else move_timeout
        line = self.commands.move_line(angle_deg, feed)
        self.command(line)
        deadline = time.monotonic() + limit
        seen_motion = False
        idle_polls = 0
        while True:
            st = self.status()
            if st.state == "Alarm":
                raise GrblAlarm(f"controller went into Alarm state during {line!r}")
            if st.state == "Idle":
                idle_polls += 1
                x = self.position_deg(st)
                if seen_motion or idle_polls >= 3 or (x is not None and abs(x - angle_deg) <= tolerance_deg):
                    return st
            else:
                idle_polls = 0
                seen_motion = seen_motion or st.state in ("Run", "Jog")
            if time.monotonic() >= deadline:
                raise GrblTimeout(f"move {line!r} did not finish within {limit:.1f} s "
                                  f"(controller state {st.state})")
            if self.poll_s:
                time.sleep(self.poll_s)

    def laser(self, on: bool) -> None:
        """Switch the laser on or off (the configured laser_on / laser_off commands)."""
        self.command(self.commands.laser_on if on else self.commands.laser_off)
        self.laser_is_on = bool(on)

    def safe_laser_off(self) -> bool:
        """Switch the laser off if the controller can still be reached; never raises.

        Sends the laser-off command; if that fails (alarm lock, no answer) sends the soft reset,
        which stops the spindle/laser output on GRBL. Returns True when the laser-off command
        was acknowledged.
        """
        if self._ser is None:
            return False
        try:
            self.command(self.commands.laser_off, timeout=min(self.timeout, 2.0))
            self.laser_is_on = False
            return True
        except HardwareError as exc:
            log.warning("laser-off command failed (%s); sending soft reset", exc)
        except Exception as exc:  # a dead link: still try the reset byte below
            log.warning("laser-off command failed (%s); sending soft reset", exc)
        try:
            self._ser.write(self.commands.reset.encode())
            self._ser.flush()
        except Exception as exc:
            log.warning("soft reset failed too (%s); check the laser", exc)
        return False
