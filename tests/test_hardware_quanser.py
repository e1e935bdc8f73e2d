"""The quanser backend against a fake ``quanser.hardware`` that records every HIL call."""

from __future__ import annotations

import math
import sys
import time
import types

import numpy as np
import pytest

from aero_jax.hardware.backend import AmplifierFault, HardwareFault, SensorReadError, WatchdogExpired
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.quanser import INSTALL_HINT, QuanserBackend, import_hil
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig, safe_stop


class HILError(Exception):
    pass


def make_fake_hil(
    counts=(0,),
    reload_ok=True,
    fail_read_at=None,
    amp_fault_at=None,
    expired=False,
    unplug_at_read=None,
    hang_at_read=None,
    refuse_expiration_states=False,
    unplug_at_drive_write=None,
):
    """A stand-in for ``quanser.hardware``: ``module.log`` lists ``(name, args)`` of each call.

    ``module.unplug()`` makes every later analog write fail as a USB disconnect does
    (``HILError(-1044)``); ``module.unplug(everything=True)`` (or ``unplug_at_read``: at that
    encoder read; ``unplug_at_drive_write``: at that non-zero analog write, which fails) every call.
    ``module.hang()`` (or ``hang_at_read``) makes every later call block
    until ``module.release()``: a device that stopped answering. ``amp_fault_at``: from this
    encoder read on, the amplifier fault inputs read 1. A watchdog that has expired
    (``expired=True``: one left by a killed run; ``module.expire()``; a failed reload) refuses
    every I/O call until ``watchdog_clear``, as Quanser documents. ``refuse_expiration_states``:
    a card that does not let them be configured.
    """
    import threading

    log = []
    state = {"unplugged": False, "everything": False, "expired": bool(expired)}
    released = threading.Event()
    hanging = threading.Event()

    class DigitalState:
        LOW = 0
        HIGH = 1
        TRISTATE = 2

    def io(name, *args):
        """Every call goes through here: hang, unplug, expired watchdog."""
        if hanging.is_set() and not released.is_set():
            log.append((name + "_hanging", ()))
            released.wait(30)
        if state["everything"]:
            log.append((name + "_failed", ()))
            raise HILError("-1044: the device was disconnected")
        if state["expired"] and name not in ("watchdog_clear", "watchdog_is_expired", "close", "open"):
            log.append((name + "_refused", ()))
            raise HILError("-1073: the watchdog has expired; clear it before any further I/O")

    class HIL:
        def __init__(self):
            self.reads = 0

        def _rec(self, name, *args):
            log.append((name, tuple(np.asarray(a).tolist() if isinstance(a, np.ndarray) else a for a in args)))

        def open(self, board_type, board_id):
            io("open")
            self._rec("open", board_type, board_id)

        def write_analog(self, channels, n, buf):
            if unplug_at_drive_write is not None and buf[0] != 0.0:
                state["drive_writes"] = state.get("drive_writes", 0) + 1
                if state["drive_writes"] == unplug_at_drive_write:
                    state["everything"] = True
            io("write_analog")
            assert len(channels) == n == len(buf)
            if state["unplugged"]:
                self._rec("write_analog_failed", channels, buf)
                raise HILError("-1044: the device was disconnected")
            self._rec("write_analog", channels, buf)

        def set_digital_directions(self, inputs, n_in, outputs, n_out):
            io("set_digital_directions")
            assert (0 if inputs is None else len(inputs)) == n_in and len(outputs) == n_out
            self._rec("set_digital_directions", inputs, outputs)

        def read_digital(self, channels, n, buf):
            io("read_digital")
            assert len(channels) == n == len(buf)
            self._rec("read_digital", channels)
            fault = amp_fault_at is not None and self.reads > amp_fault_at
            buf[:] = 1 if fault else 0

        def write_digital(self, channels, n, buf):
            io("write_digital")
            assert len(channels) == n == len(buf)
            self._rec("write_digital", channels, buf)

        def set_encoder_counts(self, channels, n, buf):
            io("set_encoder_counts")
            self._rec("set_encoder_counts", channels, buf)

        def read_encoder(self, channels, n, buf):
            if unplug_at_read is not None and self.reads == unplug_at_read:
                state["everything"] = True
            if hang_at_read is not None and self.reads == hang_at_read:
                hanging.set()
            io("read_encoder")
            self._rec("read_encoder", channels)
            if fail_read_at is not None and self.reads == fail_read_at:
                raise HILError("-1234: device disconnected")
            buf[0] = counts[min(self.reads, len(counts) - 1)]
            self.reads += 1

        def watchdog_set_analog_expiration_state(self, channels, n, volts):
            io("watchdog_set_analog_expiration_state")
            if refuse_expiration_states:
                raise HILError("-1077: the card does not support watchdog expiration states")
            self._rec("watchdog_set_analog_expiration_state", channels, volts)

        def watchdog_set_digital_expiration_state(self, channels, n, states):
            io("watchdog_set_digital_expiration_state")
            self._rec("watchdog_set_digital_expiration_state", channels, states)

        def watchdog_start(self, timeout):
            io("watchdog_start")
            self._rec("watchdog_start", timeout)

        def watchdog_reload(self):
            io("watchdog_reload")
            self._rec("watchdog_reload")
            if not reload_ok:
                state["expired"] = True
            return reload_ok

        def watchdog_is_expired(self):
            io("watchdog_is_expired")
            return state["expired"]

        def watchdog_clear(self):
            io("watchdog_clear")
            self._rec("watchdog_clear")
            state["expired"] = False

        def watchdog_stop(self):
            io("watchdog_stop")
            self._rec("watchdog_stop")

        def task_stop_all(self):
            io("task_stop_all")
            self._rec("task_stop_all")

        def task_delete_all(self):
            io("task_delete_all")
            self._rec("task_delete_all")

        def close(self):
            io("close")
            self._rec("close")

    mod = types.ModuleType("quanser.hardware")
    mod.HIL, mod.HILError, mod.DigitalState, mod.log = HIL, HILError, DigitalState, log
    mod.unplug = lambda everything=False: state.update(unplugged=True, everything=everything)
    mod.expire = lambda: state.update(expired=True)
    mod.hang = hanging.set
    mod.release = released.set
    return mod


def names(log):
    return [n for n, _ in log]


def test_startup_channels_and_order():
    hil = make_fake_hil(counts=(720,))
    be = QuanserBackend(hil_module=hil, watchdog_timeout=0.4)
    be.open()
    assert hil.log[0] == ("open", ("quanser_aero2_usb", "0"))
    assert hil.log[1] == ("watchdog_clear", ()), "QUARC's start-up: the watchdog cleared before any write"
    assert hil.log[2] == ("write_analog", ([0, 1], [0.0, -0.0]))  # 0 V before anything else
    assert hil.log[3] == ("set_digital_directions", (None, [0, 1]))  # the enables are outputs
    assert hil.log[4] == ("write_digital", ([0, 1], [0, 0]))  # and low
    assert hil.log[5] == ("set_encoder_counts", ([2], [0]))  # pitch encoder zeroed
    assert hil.log[6] == ("watchdog_set_analog_expiration_state", ([0, 1], [0.0, 0.0]))
    assert hil.log[7] == ("watchdog_set_digital_expiration_state", ([0, 1], [0, 0]))  # amps off
    assert ("write_digital", ([0, 1], [1, 1])) not in hil.log, "the amplifier stays off until enable()"
    hil.log.clear()
    be.enable()
    n = names(hil.log)
    assert n.index("watchdog_start") < n.index("write_digital"), "never an amplifier without a watchdog"
    assert ("watchdog_start", (0.4,)) in hil.log
    assert ("write_digital", ([0, 1], [1, 1])) in hil.log
    assert hil.log[-1] == ("read_digital", ([0, 1],)), "the amplifier's fault inputs read back after enabling"
    hil.log.clear()
    be.write_voltage(7.5)
    assert hil.log == [("write_analog", ([0, 1], [7.5, -7.5]))]  # motors in opposition, no 15 V clip
    be.write_voltage(-22.0)
    assert hil.log[-1] == ("write_analog", ([0, 1], [-22.0, 22.0]))
    hil.log.clear()
    r = be.read()
    # reload after the read, then the amplifier's fault inputs
    assert hil.log == [("read_encoder", ([2],)), ("watchdog_reload", ()), ("read_digital", ([0, 1],))]
    assert r.counts == 720 and r.pitch == pytest.approx(2 * math.pi * 720 / 2880)  # 90 deg


def test_pitch_sign():
    be = QuanserBackend(hil_module=make_fake_hil(counts=(-40,)), pitch_sign=-1.0)
    be.open()
    be.enable()
    assert be.read().pitch == pytest.approx(2 * math.pi * 40 / 2880)


def _session(events, hil, n_periods, error=None):
    be = QuanserBackend(hil_module=hil)
    # The fake's counts move from the first read: no start-up zero check here (it has its own test).
    device = Device(be, FakeClock(), SafetyConfig(max_voltage=18.0, stuck_steps=0, zero_tol=0), None, events)
    with pytest.raises(error) if error else _nullcontext():
        with device:
            for _ in range(n_periods):
                device.period(30.0)  # asks for more than the limit
            if error is KeyboardInterrupt:
                raise KeyboardInterrupt
    return events


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _check_shutdown(log):
    """The safe stop's calls: 0 V, then disable (amplifier off, 0 V again, watchdog stop), then
    tasks stopped and deleted and the card closed, nothing after."""
    n = names(log)
    last_analog = max(i for i, x in enumerate(n) if x == "write_analog")
    last_digital = max(i for i, x in enumerate(n) if x == "write_digital")
    assert log[last_analog] == ("write_analog", ([0, 1], [0.0, -0.0])), "0 V is the last voltage"
    assert log[last_digital] == ("write_digital", ([0, 1], [0, 0])), "amplifier disabled"
    assert log[last_digital - 1] == ("write_analog", ([0, 1], [0.0, -0.0])), "0 V before disable too"
    assert (
        last_digital
        < last_analog
        < n.index("watchdog_stop")
        < n.index("task_stop_all")
        < n.index("task_delete_all")
        < n.index("close")
        == len(n) - 1
    )


@pytest.mark.parametrize("how", ["normal", "ctrl-c"])
def test_shutdown_order_and_voltage_limit(how, twin):
    hil = make_fake_hil(counts=tuple(range(0, 100, 3)))
    events = _session(twin.events(), hil, 5, KeyboardInterrupt if how == "ctrl-c" else None)
    _check_shutdown(hil.log)
    driven = [args[1][0] for name, args in hil.log if name == "write_analog"]
    assert max(abs(v) for v in driven) == 18.0, "clamped to the user limit"
    reasons = [f["reason"] for e, f in events.log if e == "safe_stop"]
    assert reasons == ["interrupted (Ctrl-C)" if how == "ctrl-c" else "normal end"]
    steps = [f["step"] for e, f in events.log if e == "shutdown"]
    assert steps == ["0 V written", "amplifier disabled", "device closed"]


def test_failed_read_stops_safely(twin):
    hil = make_fake_hil(counts=tuple(range(50)), fail_read_at=4)
    events = _session(twin.events(), hil, 10, SensorReadError)
    _check_shutdown(hil.log)
    assert any("SensorReadError" in f.get("reason", "") for e, f in events.log if e == "safe_stop")


def test_watchdog_expiry_stops_safely(twin):
    hil = make_fake_hil(counts=tuple(range(50)), reload_ok=False)
    _session(twin.events(), hil, 3, WatchdogExpired)
    _check_shutdown(hil.log)


def test_import_via_sys_modules(monkeypatch):
    hil = make_fake_hil()
    pkg = types.ModuleType("quanser")
    pkg.hardware = hil
    monkeypatch.setitem(sys.modules, "quanser", pkg)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hil)
    be = QuanserBackend()  # no module given: imports "quanser.hardware" at open()
    be.open()
    assert hil.log[0][0] == "open"
    be.close()


def test_missing_sdk_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "quanser", None)  # makes "import quanser" fail
    monkeypatch.delitem(sys.modules, "quanser.hardware", raising=False)
    with pytest.raises(ImportError) as err:
        import_hil()
    assert "Quanser SDK" in str(err.value) and "pip install" in str(err.value)
    assert INSTALL_HINT in str(err.value)
    with pytest.raises(ImportError):
        QuanserBackend().open()


def test_cli_refuses_fake_clock_on_hardware(capsys):
    from aero_jax.hardware.cli import main

    assert main(["eval", "--backend", "quanser", "--no-realtime", "--policy", "nowhere-that-exists"]) == 2
    err = capsys.readouterr().err.strip()
    assert "sim backend only" in err and len(err.splitlines()) == 1


def test_check_command_through_the_cli_on_fake_hardware(monkeypatch, capsys):
    """``check --backend quanser`` end to end in real time (about 2.5 s) on the fake HIL."""
    from aero_jax.hardware.cli import main

    hil = make_fake_hil(counts=(0,))
    pkg = types.ModuleType("quanser")
    pkg.hardware = hil
    monkeypatch.setitem(sys.modules, "quanser", pkg)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hil)
    assert main(["check", "--backend", "quanser", "--seconds", "0.5", "--log-level", "WARNING"]) == 0
    assert "no motion" in capsys.readouterr().out
    volts = [args[1][0] for name, args in hil.log if name == "write_analog"]
    assert max(volts) == 3.0 and volts[-1] == 0.0
    _check_shutdown(hil.log)


# --------------------------------------------------------------------------------------
# Issue 16: a USB disconnect during the stop, and the amplifier's read-back
# --------------------------------------------------------------------------------------


def test_disable_turns_the_amplifier_off_even_when_the_analog_write_fails():
    """A USB disconnect fails the 0 V write (HILError -1044): the amplifier still goes off, the
    failure is reported, and the watchdog is left running to expire (issue 38: it used to be
    stopped, and then nothing cut a drive the stop had not removed)."""
    hil = make_fake_hil(counts=(0,))
    be = QuanserBackend(hil_module=hil)
    be.open()
    be.enable()
    be.write_voltage(24.0)
    hil.unplug()
    hil.log.clear()
    with pytest.raises(HardwareFault, match="0 V"):
        be.disable()
    n = names(hil.log)
    assert n[0] == "write_digital" and hil.log[0] == ("write_digital", ([0, 1], [0, 0])), (
        "amplifier off before anything else"
    )
    assert "write_analog_failed" in n and "watchdog_stop" not in n
    assert n.index("write_digital") < n.index("write_analog_failed")
    assert be.watchdog_running and be.left_to_expire


def test_unplugged_card_mid_run_still_disables_and_closes(twin):
    hil = make_fake_hil(counts=tuple(range(0, 60, 2)))
    events = twin.events()
    be = QuanserBackend(hil_module=hil)
    device = Device(be, FakeClock(), SafetyConfig(stuck_steps=0, zero_tol=0), None, events)
    with pytest.raises(KeyboardInterrupt):
        with device:
            device.period(24.0)
            hil.unplug()
            raise KeyboardInterrupt
    n = names(hil.log)
    after = n[n.index("write_analog_failed") :]
    assert ("write_digital", ([0, 1], [0, 0])) in hil.log[len(n) - len(after) :]
    assert "watchdog_stop" not in after and after[-1] == "close"  # left to expire (issue 38)
    failed = [f["step"] for e, f in events.log if e == "shutdown_failed"]
    ok = [f["step"] for e, f in events.log if e == "shutdown"]
    assert failed == ["0 V written", "amplifier disabled"] and ok == ["device closed"]


def test_amplifier_fault_is_read_back_and_stops_the_run(twin):
    hil = make_fake_hil(counts=tuple(range(50)), amp_fault_at=4)
    events = _session(twin.events(), hil, 10, AmplifierFault)
    _check_shutdown(hil.log)
    assert any("AmplifierFault" in f.get("reason", "") for e, f in events.log if e == "safe_stop")


def test_amplifier_read_back_can_be_turned_off():
    hil = make_fake_hil(counts=(0,), amp_fault_at=0)
    be = QuanserBackend(hil_module=hil, amp_fault_inputs=())
    be.open()
    be.enable()
    be.read()
    assert "read_digital" not in names(hil.log)


# --------------------------------------------------------------------------------------
# Issue 27: an expired watchdog, HIL errors from every call, an unplugged or hung card
# --------------------------------------------------------------------------------------


def _fake_sdk(monkeypatch, hil):
    pkg = types.ModuleType("quanser")
    pkg.hardware = hil
    monkeypatch.setitem(sys.modules, "quanser", pkg)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hil)


def test_a_watchdog_left_expired_by_a_killed_run_is_cleared_before_any_write():
    """Quanser: once the watchdog has expired the card refuses I/O until it is cleared, and
    QUARC's start-up clears it right after opening. The old open() wrote 0 V first: the first run
    after a killed one failed at open (a raw HILError)."""
    hil = make_fake_hil(expired=True)
    be = QuanserBackend(hil_module=hil)
    be.open()
    be.enable()
    assert names(hil.log)[:3] == ["open", "watchdog_clear", "write_analog"]
    assert not any(n.endswith("_refused") for n in names(hil.log))


def test_the_stop_after_a_watchdog_expiry_clears_it_and_completes(twin):
    hil = make_fake_hil(counts=(0,))
    be = QuanserBackend(hil_module=hil)
    be.open()
    be.enable()
    hil.expire()  # the card refuses I/O from now on
    with pytest.raises(HardwareFault):
        be.write_voltage(5.0)  # a drive command on an expired card is a fault ...
    assert safe_stop(be, twin.events(), "test") == []  # ... and the stop clears it and completes
    assert hil.log[-1] == ("close", ())


@pytest.mark.parametrize("call", ["write_voltage", "enable", "disable", "read", "open", "close"])
def test_a_hil_error_from_any_call_is_a_hardware_fault(call):
    """A USB unplug: every HIL call raises HILError; each backend call turns it into a
    HardwareFault naming the call (write, enable and disable let it through as a HILError, and
    ``check`` ended in a traceback)."""
    hil = make_fake_hil(counts=(0,))
    be = QuanserBackend(hil_module=hil)
    if call != "open":
        be.open()
        be.enable()
    hil.unplug(everything=True)
    fn = {"write_voltage": lambda: be.write_voltage(3.0)}.get(call, getattr(be, call))
    with pytest.raises(HardwareFault):
        fn()


def test_a_card_that_refuses_the_expiration_states_is_refused_unless_asked():
    hil = make_fake_hil(refuse_expiration_states=True)
    with pytest.raises(HardwareFault, match="--watchdog-states card-default"):
        QuanserBackend(hil_module=hil).open()
    assert ("write_digital", ([0, 1], [1, 1])) not in hil.log, "nothing was enabled"
    be = QuanserBackend(hil_module=make_fake_hil(refuse_expiration_states=True), require_expiration_states=False)
    be.open()
    assert not be.expiration_states_set


@pytest.mark.parametrize("fault", ["unplug", "hang"])
def test_check_on_an_unplugged_or_hung_card_is_one_line_and_exit_4(fault, monkeypatch, capsys):
    """``check`` on the fake card, which is unplugged (every call fails) or stops answering (every
    call hangs) while the drive is on: one line saying the stop could not complete, exit 4 (an
    unplug was a HILError traceback)."""
    from aero_jax.hardware.cli import main

    hil = make_fake_hil(counts=(0,), **({"unplug_at_drive_write": 3} if fault == "unplug" else {"hang_at_read": 19}))
    _fake_sdk(monkeypatch, hil)
    try:
        code = main(
            ["check", "--backend", "quanser", "--seconds", "0.5", "--call-timeout-s", "0.2", "--log-level", "CRITICAL"]
        )
    finally:
        hil.release()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 4 and len(err) == 1 and "the stop could not complete" in err[0] and "watchdog" in err[0], err
    driven = [args[1][0] for name, args in hil.log if name == "write_analog"]
    assert 3.0 in driven, "the fault came while the drive was on"
    if fault == "unplug":
        assert "write_analog_failed" in names(hil.log), "a failed drive write (HILError) was a traceback"


# --------------------------------------------------------------------------------------
# Issue 38: a stop that fails part-way leaves the watchdog to expire
# --------------------------------------------------------------------------------------


def _failing_from(hil, analog_from: int, digital_from: int):
    """``hil`` whose ``write_analog`` fails from call ``analog_from`` on and ``write_digital``
    from call ``digital_from`` on (1-based; the watchdog calls keep working); it records the
    seconds from the last watchdog reload to ``close`` as ``hil.close_after_s``."""
    base = hil.HIL
    counts = {"write_analog": 0, "write_digital": 0}

    class Failing(base):
        def write_analog(self, channels, n, buf):
            counts["write_analog"] += 1
            if counts["write_analog"] >= analog_from:
                self._rec("write_analog_failed", channels, buf)
                raise HILError("-1044: injected")
            return super().write_analog(channels, n, buf)

        def write_digital(self, channels, n, buf):
            counts["write_digital"] += 1
            if counts["write_digital"] >= digital_from:
                self._rec("write_digital_failed", channels, buf)
                raise HILError("-1044: injected")
            return super().write_digital(channels, n, buf)

        def watchdog_reload(self):
            hil.last_reload_t = time.monotonic()
            return super().watchdog_reload()

        def close(self):
            hil.close_after_s = time.monotonic() - getattr(hil, "last_reload_t", time.monotonic())
            return super().close()

    hil.HIL = Failing
    return hil


def test_a_stop_that_fails_part_way_leaves_the_watchdog_running_to_expire(monkeypatch, capsys):
    """The issue's probe: ``write_analog`` failing from call 21 and ``write_digital`` from call 3
    (enable's), ``check --backend quanser --seconds 1``: exit 4 saying only the watchdog cuts the
    drive, but ``disable()`` had stopped it: +3 V and the enables on, nothing to cut them. Now
    the watchdog is never stopped after a failed step, and the card is closed only after its
    timeout has passed without a reload (it has expired by then)."""
    from aero_jax.hardware.cli import main

    hil = _failing_from(make_fake_hil(counts=tuple(range(0, 400, 2))), analog_from=21, digital_from=3)
    _fake_sdk(monkeypatch, hil)
    code = main(["check", "--backend", "quanser", "--seconds", "1", "--watchdog-s", "0.2", "--log-level", "CRITICAL"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 4 and "watchdog" in err[-1], err
    n = names(hil.log)
    assert "watchdog_start" in n and "watchdog_stop" not in n, "the watchdog must be left to expire"
    last_reload = max(t for t, (name, _) in enumerate(hil.log) if name == "watchdog_reload")
    assert n.index("close") > last_reload
    assert hil.close_after_s >= 0.2, "closed before the watchdog could expire"
