"""GRBL 1.1: the reply parser (pure functions), the driver on loop:// and on a pseudo-terminal,
and the simulated head (sim://). No sleeps: the look-alikes count polls, waits use deadlines."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from grbl_lookalike import PtyGrbl  # noqa: E402

from lvlgpu.errors import HardwareError, InputError
from lvlgpu.hardware.grbl import (ALARM_TEXTS, ERROR_TEXTS, GrblAlarm, GrblCommands, GrblError, GrblHead,
                                  GrblTimeout, banner_version, parse_reply, parse_status)
from lvlgpu.hardware.simulated import Faults, GrblMachine, machine_from_url

# -- parser --------------------------------------------------------------------------------------


def test_status_report_mpos_bf_fs():
    st = parse_status("<Run|MPos:12.500,-1.250,0.000|Bf:15,128|FS:500,1000>\r")
    assert st.state == "Run" and st.substate is None
    assert st.mpos == (12.5, -1.25, 0.0) and st.wpos is None
    assert st.buffer == (15, 128)
    assert (st.feed, st.spindle) == (500.0, 1000.0)
    assert st.work_x() == 12.5


def test_status_report_wpos_substate_and_wco():
    st = parse_status("<Hold:1|WPos:-3.000,0.000,0.000|F:250|Pn:XZ|Ov:100,100,100>")
    assert (st.state, st.substate) == ("Hold", 1)
    assert st.wpos == (-3.0, 0.0, 0.0) and st.feed == 250.0 and st.spindle is None
    assert st.fields["Pn"] == "XZ" and st.work_x() == -3.0
    # MPos with a work offset: work X = MPos - WCO (from this report, or one remembered earlier)
    st = parse_status("<Idle|MPos:100.000,0.000,0.000|FS:0,0|WCO:90.000,0.000,0.000>")
    assert st.work_x() == pytest.approx(10.0)
    st = parse_status("<Idle|MPos:100.000,0.000,0.000|FS:0,0>")
    assert st.work_x((40.0, 0.0, 0.0)) == pytest.approx(60.0)


@pytest.mark.parametrize("bad", ["Idle|MPos:0,0,0", "<>", "<Idle|MPos:a,b,c>", "<Idle|Bf:15>",
                                 "<Idle|Junk>", "<Hold:x|MPos:0,0,0>"])
def test_bad_status_reports_raise_value_error(bad):
    with pytest.raises(ValueError):
        parse_status(bad)


def test_reply_kinds_and_codes():
    assert parse_reply("ok\r").kind == "ok"
    r = parse_reply("error:9")
    assert (r.kind, r.code) == ("error", 9) and "locked out during alarm" in r.text
    r = parse_reply("ALARM:1")
    assert (r.kind, r.code) == ("alarm", 1) and "hard limit" in r.text
    assert parse_reply("error:99").text == "unknown error code"
    r = parse_reply("Grbl 1.1h ['$' for help]")
    assert r.kind == "banner" and banner_version(r.line) == "1.1h"
    r = parse_reply("[MSG:'$H'|'$X' to unlock]")
    assert (r.kind, r.text) == ("message", "'$H'|'$X' to unlock")
    assert parse_reply("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]").kind == "message"
    assert parse_reply("$100=250.000").kind == "setting"
    assert parse_reply("").kind == "empty"
    assert parse_reply("<Idle|MPos:oops>").kind == "other"  # a garbled report is not a status
    assert parse_reply("<Idle|MPos:1.000,2.000,3.000|FS:0,0>").status.mpos == (1.0, 2.0, 3.0)
    assert 20 in ERROR_TEXTS and 9 in ALARM_TEXTS


def test_commands_are_configurable_and_checked():
    c = GrblCommands(move="G0 X{angle:.2f}", laser_on="M106 S255", laser_off="M107")
    assert c.move_line(12.3456, 100) == "G0 X12.35"
    assert GrblCommands().move_line(7.5, 1800) == "G90 G1 X7.5000 F1800"
    with pytest.raises(InputError, match="--move-cmd"):
        GrblCommands(move="G1 X{position}")
    with pytest.raises(InputError, match="--laser-off-cmd"):
        GrblCommands(laser_off=" ")


# -- driver on loop:// and on a pty --------------------------------------------------------------


def test_loop_url_is_a_silent_controller_and_times_out():
    """loop:// echoes the host's own bytes: no banner ever comes, so connecting must fail fast."""
    t0 = time.monotonic()
    with pytest.raises(GrblTimeout, match="banner"):
        GrblHead("loop://", timeout=0.2, boot_timeout=0.3).open()
    assert time.monotonic() - t0 < 3.0


def test_unopenable_port_is_a_hardware_error():
    with pytest.raises(HardwareError, match="cannot open serial port"):
        GrblHead("/dev/lvlgpu-no-such-port", timeout=0.2).open()


def test_driver_on_pty_unlocks_moves_and_switches_laser():
    with PtyGrbl(start_in_alarm=True, run_polls=3) as g:
        with GrblHead(g.path, timeout=0.5, poll_s=0) as head:
            assert head.version == "1.1f"
            final = head.move_to(45.0, feed=1800)
            assert final.state == "Idle" and head.position_deg(final) == 45.0
            head.laser(True)
            assert g.wait_for(lambda s: s.laser, 1.0) and head.laser_is_on
        assert g.wait_for(lambda s: s.lines[-1:] == ["M5"], 1.0)
        assert not g.laser
        assert g.lines[:3] == ["", "", "$X"]  # wake, then unlock after the Alarm at connection
        assert "G90 G1 X45.0000 F1800" in g.lines
        # it waited through the Run reports: three Run polls, then one Idle
        statuses = [e for e in g.events if e == ("status",)]
        assert len(statuses) >= 1 + 3 + 1


def test_error_reply_raises_with_the_controllers_message_and_laser_off_is_sent():
    with PtyGrbl(error_at_move=2) as g:
        with pytest.raises(GrblError, match=r"error:9 \(G-code locked out") as info:
            with GrblHead(g.path, timeout=0.5, poll_s=0) as head:
                head.move_to(0.0, feed=1000)
                head.laser(True)
                head.move_to(10.0, feed=1000)
        assert info.value.code == 9
        assert g.wait_for(lambda s: "M5" in s.lines, 1.0)
        assert g.lines.index("M5") > g.lines.index("G90 G1 X10.0000 F1000")
        assert not g.laser


def test_alarm_raises_and_laser_off_falls_back_to_reset():
    with PtyGrbl(alarm_at_move=2) as g:
        with pytest.raises(GrblAlarm, match="ALARM:1") as info:
            with GrblHead(g.path, timeout=0.5, poll_s=0) as head:
                head.move_to(0.0, feed=1000)
                head.laser(True)
                head.move_to(10.0, feed=1000)
        assert info.value.code == 1
        # M5 is locked out in Alarm (error:9), so the driver sends the soft reset after it
        assert g.wait_for(lambda s: s.events[-1] == ("reset",), 1.0)
        assert "M5" in g.lines


def test_silent_controller_mid_move_times_out_quickly():
    with PtyGrbl(silent_after_moves=2) as g:
        t0 = time.monotonic()
        with pytest.raises(GrblTimeout, match=r"no answer from the controller .* within 0.3 s"):
            with GrblHead(g.path, timeout=0.3, poll_s=0) as head:
                head.move_to(0.0, feed=1000)
                head.move_to(10.0, feed=1000)
        # one status timeout, one for M5 (and the reset byte)
        assert time.monotonic() - t0 < 3.0
        assert g.wait_for(lambda s: s.lines[-1] == "M5", 1.0)


def test_keyboard_interrupt_switches_the_laser_off():
    with PtyGrbl() as g:
        with pytest.raises(KeyboardInterrupt):
            with GrblHead(g.path, timeout=0.5, poll_s=0) as head:
                head.laser(True)
                assert g.wait_for(lambda s: s.laser, 1.0)
                raise KeyboardInterrupt
        assert g.wait_for(lambda s: not s.laser and s.lines[-1] == "M5", 1.0)


def test_custom_command_strings_reach_the_controller():
    cmds = GrblCommands(move="G90 G0 X{angle:.2f}", laser_on="M3 S255", laser_off="M5 S0")
    with PtyGrbl() as g:
        with GrblHead(g.path, timeout=0.5, poll_s=0, commands=cmds) as head:
            head.move_to(30.0, feed=500)
            head.laser(True)
        assert g.wait_for(lambda s: s.lines[-1] == "M5 S0", 1.0)
        assert "G90 G0 X30.00" in g.lines and "M3 S255" in g.lines


def test_bad_driver_arguments_name_the_flag():
    with pytest.raises(InputError, match="--baud"):
        GrblHead("sim://", baudrate=0)
    with pytest.raises(InputError, match="--timeout"):
        GrblHead("sim://", timeout=0)


# -- the simulated head --------------------------------------------------------------------------


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _feed(m: GrblMachine, text: str) -> list[str]:
    m.receive(text.encode())
    return [ln for ln in m.take_output().decode().split("\r\n") if ln]


def test_simulated_machine_motion_is_timed_by_its_clock():
    clock = _Clock()
    m = GrblMachine(move_time_per_turn_s=3.6, clock=clock)  # 10 ms per degree
    assert _feed(m, "\x18") == ["Grbl 1.1h ['$' for help]"]
    assert _feed(m, "G90 G1 X90 F1800\n") == ["ok"]
    assert _feed(m, "?")[0].startswith("<Run|MPos:0.000")
    clock.t = 0.45
    assert _feed(m, "?")[0].startswith("<Run|MPos:45.000")
    clock.t = 1.0
    assert _feed(m, "?")[0].startswith("<Idle|MPos:90.000")
    assert _feed(m, "M3 S1000\n") == ["ok"] and m.laser
    assert _feed(m, "G91 G1 X-30\n") == ["ok"]
    clock.t = 2.0
    assert parse_status(_feed(m, "?")[0]).mpos[0] == 60.0
    assert _feed(m, "M5\n") == ["ok"] and not m.laser
    assert _feed(m, "G1 X1 Y\n") == ["error:20"]


def test_simulated_machine_faults_and_alarm_lock():
    m = GrblMachine(move_time_per_turn_s=0, faults=Faults(alarm_at=2))
    _feed(m, "\x18")
    assert _feed(m, "G1 X10 F100\n") == ["ok"]
    assert _feed(m, "M3\n") == ["ok"]
    assert _feed(m, "G1 X20\n") == ["ok", "ALARM:1", "[MSG:Reset to continue]"]
    assert not m.laser and _feed(m, "M5\n") == ["error:9"]
    assert _feed(m, "$X\n") == ["[MSG:Caution: Unlocked]", "ok"]
    m = machine_from_url("sim://?silent_after=1&move_time=0")
    _feed(m, "\x18")
    assert _feed(m, "G1 X5 F100\n") == ["ok"]
    assert _feed(m, "?") == [] and _feed(m, "M5\n") == []


def test_sim_url_options_are_checked():
    import serial

    with pytest.raises(serial.SerialException, match="unknown sim:// option"):
        machine_from_url("sim://?colour=red")
    with pytest.raises(HardwareError, match="cannot open serial port"):
        GrblHead("sim://?move_time=fast").open()


def test_driver_on_sim_url_with_alarm_on_start():
    with GrblHead("sim://?alarm_on_start=1&move_time=0.01", timeout=0.5, poll_s=0) as head:
        machine = head._ser.machine
        for k in range(4):
            assert head.position_deg(head.move_to(90.0 * k, feed=3600)) == pytest.approx(90.0 * k)
        head.laser(True)
        assert machine.laser
    assert not machine.laser and "$X" in machine.lines and machine.lines[-1] == "M5"
