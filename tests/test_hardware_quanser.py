"""The quanser backend against a fake ``quanser.hardware`` that records every HIL call."""

from __future__ import annotations

import math
import sys
import types

import numpy as np
import pytest

from aero_jax.hardware.backend import AmplifierFault, HardwareFault, SensorReadError, WatchdogExpired
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.quanser import INSTALL_HINT, QuanserBackend, import_hil
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig


class HILError(Exception):
    pass


def make_fake_hil(counts=(0,), reload_ok=True, fail_read_at=None, amp_fault_at=None):
    """A stand-in for ``quanser.hardware``: ``module.log`` lists ``(name, args)`` of each call.

    ``module.unplug()`` makes every later analog write fail as a USB disconnect does
    (``HILError(-1044)``); ``amp_fault_at``: from this encoder read on, the amplifier fault
    inputs read 1.
    """
    log = []
    state = {"unplugged": False}

    class DigitalState:
        LOW = 0
        HIGH = 1
        TRISTATE = 2

    class HIL:
        def __init__(self):
            self.reads = 0
            self.expired = False

        def _rec(self, name, *args):
            log.append((name, tuple(np.asarray(a).tolist() if isinstance(a, np.ndarray) else a for a in args)))

        def open(self, board_type, board_id):
            self._rec("open", board_type, board_id)

        def write_analog(self, channels, n, buf):
            assert len(channels) == n == len(buf)
            if state["unplugged"]:
                self._rec("write_analog_failed", channels, buf)
                raise HILError("-1044: the device was disconnected")
            self._rec("write_analog", channels, buf)

        def read_digital(self, channels, n, buf):
            assert len(channels) == n == len(buf)
            self._rec("read_digital", channels)
            fault = amp_fault_at is not None and self.reads > amp_fault_at
            buf[:] = 1 if fault else 0

        def write_digital(self, channels, n, buf):
            assert len(channels) == n == len(buf)
            self._rec("write_digital", channels, buf)

        def set_encoder_counts(self, channels, n, buf):
            self._rec("set_encoder_counts", channels, buf)

        def read_encoder(self, channels, n, buf):
            self._rec("read_encoder", channels)
            if fail_read_at is not None and self.reads == fail_read_at:
                raise HILError("-1234: device disconnected")
            buf[0] = counts[min(self.reads, len(counts) - 1)]
            self.reads += 1

        def watchdog_set_analog_expiration_state(self, channels, n, volts):
            self._rec("watchdog_set_analog_expiration_state", channels, volts)

        def watchdog_set_digital_expiration_state(self, channels, n, states):
            self._rec("watchdog_set_digital_expiration_state", channels, states)

        def watchdog_start(self, timeout):
            self._rec("watchdog_start", timeout)

        def watchdog_reload(self):
            self._rec("watchdog_reload")
            return reload_ok

        def watchdog_is_expired(self):
            return self.expired

        def watchdog_clear(self):
            self._rec("watchdog_clear")

        def watchdog_stop(self):
            self._rec("watchdog_stop")

        def task_stop_all(self):
            self._rec("task_stop_all")

        def task_delete_all(self):
            self._rec("task_delete_all")

        def close(self):
            self._rec("close")

    mod = types.ModuleType("quanser.hardware")
    mod.HIL, mod.HILError, mod.DigitalState, mod.log = HIL, HILError, DigitalState, log
    mod.unplug = lambda: state.update(unplugged=True)
    return mod


def names(log):
    return [n for n, _ in log]


def test_startup_channels_and_order():
    hil = make_fake_hil(counts=(720,))
    be = QuanserBackend(hil_module=hil, watchdog_timeout=0.4)
    be.open()
    assert hil.log[0] == ("open", ("quanser_aero2_usb", "0"))
    assert hil.log[1] == ("write_analog", ([0, 1], [0.0, -0.0]))  # 0 V before anything else
    assert hil.log[2] == ("set_encoder_counts", ([2], [0]))  # pitch encoder zeroed
    assert hil.log[3] == ("watchdog_set_analog_expiration_state", ([0, 1], [0.0, 0.0]))
    assert hil.log[4] == ("watchdog_set_digital_expiration_state", ([0, 1], [0, 0]))  # amps off
    assert "write_digital" not in names(hil.log), "the amplifier stays off until enable()"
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
    device = Device(be, FakeClock(), SafetyConfig(max_voltage=18.0, stuck_steps=0), None, events)
    with pytest.raises(error) if error else _nullcontext():
        with device:
            for k in range(n_periods):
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
    assert last_digital < last_analog < n.index("watchdog_stop") < n.index("task_stop_all") \
        < n.index("task_delete_all") < n.index("close") == len(n) - 1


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
    """A USB disconnect fails the 0 V write (HILError -1044): the amplifier still goes off and
    the watchdog is still stopped, and the failure is reported."""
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
    assert n[0] == "write_digital" and hil.log[0] == ("write_digital", ([0, 1], [0, 0])), \
        "amplifier off before anything else"
    assert "write_analog_failed" in n and "watchdog_stop" in n
    assert n.index("write_digital") < n.index("write_analog_failed") < n.index("watchdog_stop")


def test_unplugged_card_mid_run_still_disables_and_closes(twin):
    hil = make_fake_hil(counts=tuple(range(0, 60, 2)))
    events = twin.events()
    be = QuanserBackend(hil_module=hil)
    device = Device(be, FakeClock(), SafetyConfig(stuck_steps=0), None, events)
    with pytest.raises(KeyboardInterrupt):
        with device:
            device.period(24.0)
            hil.unplug()
            raise KeyboardInterrupt
    n = names(hil.log)
    after = n[n.index("write_analog_failed"):]
    assert ("write_digital", ([0, 1], [0, 0])) in hil.log[len(n) - len(after):]
    assert "watchdog_stop" in after and after[-1] == "close"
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
