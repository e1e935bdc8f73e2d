"""The real Quanser Aero 2 through Quanser's HIL Python API (``quanser.hardware.HIL``).

Channel map and sequences from ``docs/plant.md`` (Quanser's PAL
``pal.products.aero2.Aero2`` and the HIL SDK examples):

* board type ``quanser_aero2_usb``, identifier ``"0"`` (the QLabs virtual Aero 2 is
  ``"0@tcpip://localhost:18950"``);
* analog outputs 0, 1: the motor voltages, written ``[+V, -V]`` (the rotors in opposition);
* digital outputs 0, 1: the amplifier enables;
* encoder 2: the pitch, ``2 pi counts / 2880`` rad;
* start-up (QUARC's generated start-up for ``quanser_aero2_usb``, ``docs/hardware.md``): the
  watchdog cleared right after the card opens (a watchdog left expired by a killed run makes
  the card refuse every output until it is cleared), 0 V, the amplifier enables set as
  outputs (``set_digital_directions``) and written low, the pitch encoder's counts to 0 (the
  rest pose becomes 0 rad), the watchdog's expiration states (0 V, amplifiers low; a card that
  refuses them is refused unless ``require_expiration_states=False``, CLI ``--watchdog-states
  card-default``), then, in :meth:`QuanserBackend.enable`, the watchdog and the amplifier;
* every HIL call that fails (``HILError``: a USB unplug, an expired watchdog) is a
  :class:`~aero_jax.hardware.backend.HardwareFault` naming the call;
* shutdown: 0 V, amplifier disabled, watchdog stopped, tasks stopped and deleted, card closed;
  :meth:`QuanserBackend.disable` turns the amplifier off *before* it writes 0 V, each step in
  its own ``try`` (a USB disconnect that fails the analog write must not keep the amplifier on),
  and stops the watchdog only when both succeeded (else it is left to expire, and ``close``
  waits for that);
* read-back: the amplifier's fault inputs (digital inputs ``AMP_FAULT_INPUTS``, 1 = fault) are
  read after enabling and at every read; a fault, or an input that cannot be read, is an
  :class:`~aero_jax.hardware.backend.AmplifierFault`. The channel numbers are an assumption:
  they are those of Quanser's Qube-Servo 3 (digital input 0 "amplifier fault", documented),
  the Aero 2's own table was not found; pass ``amp_fault_inputs=()`` (CLI
  ``--amp-fault-inputs none``) if your card rejects them (the run then stops at start-up,
  before any drive, with a message saying so).

Pitfalls handled here:

* Quanser's PAL ``write_voltage`` silently clips to +-15 V; this backend calls
  ``write_analog`` directly (the host loop's safety layer clips to the user's limit, <= 24 V);
* PAL arms no watchdog; this backend configures the HIL watchdog so that a dead or hung host
  leaves both motors at 0 V and the amplifier disabled. The watchdog is reloaded by every
  ``read`` (Quanser: "at the top of the control loop, just after reading the sensors") and
  stopped while the amplifier is disabled (during the PPO update), when there is nothing to
  guard;
* buffered task readers return stale samples when read once per 0.1 s: this backend uses
  immediate I/O (``read_encoder``) and creates no task.

HIL calls assumed (names and signatures from Quanser's Python HIL documentation,
``quarc/documentation/python/hardware``; the watchdog ones could not be run here):
``HIL()``, ``open(board_type, board_identifier)``, ``write_analog(channels, n, voltages)``,
``write_digital(channels, n, states)``, ``set_encoder_counts(channels, n, counts)``,
``read_encoder(channels, n, buffer)``, ``watchdog_set_analog_expiration_state(channels, n,
voltages)``, ``watchdog_set_digital_expiration_state(channels, n, states)`` with
``DigitalState.LOW``, ``watchdog_start(timeout_s)``, ``watchdog_reload() -> bool`` (False:
it had expired), ``watchdog_is_expired()``, ``watchdog_clear()``, ``watchdog_stop()``,
``set_digital_directions(inputs, n_in, outputs, n_out)``,
``task_stop_all()``, ``task_delete_all()``, ``read_digital(channels, n, buffer)``, ``close()``,
and the exception ``HILError``.
"""

from __future__ import annotations

import importlib
import logging
import math
import time

import numpy as np

from aero_jax.hardware.backend import (
    AmplifierFault,
    HardwareFault,
    Reading,
    SensorReadError,
    WatchdogExpired,
)

log = logging.getLogger(__name__)

BOARD_TYPE = "quanser_aero2_usb"
VIRTUAL_BOARD_ID = "0@tcpip://localhost:18950"
MOTOR_CHANNELS = (0, 1)
"""Analog outputs of motor 0 and motor 1 [V]."""
AMPLIFIER_CHANNELS = (0, 1)
"""Digital outputs that enable the two amplifiers."""
PITCH_ENCODER = 2
AMP_FAULT_INPUTS = (0, 1)
"""Digital inputs read back as the amplifiers' fault flags (1 = fault); see the module docstring."""
PITCH_COUNTS_PER_REV = 2880

INSTALL_HINT = (
    "The 'quanser' backend needs Quanser's Python HIL API (the module quanser.hardware), which "
    "is not on PyPI. Install the Quanser SDK for your OS (Windows: QUARC or the Quanser SDK from "
    "quanser.com; Linux: https://github.com/quanser/quanser_sdk_linux), then install the Python "
    "wheel it ships, e.g.\n"
    '    python -m pip install --upgrade --find-links "$QSDK_DIR/python" quanser_api\n'
    '(on Windows: --find-links "%QSDK_DIR%python"). Check with: python -c "from quanser.hardware '
    'import HIL". Without a device, use --backend sim.'
)


def import_hil():
    """``quanser.hardware`` (imported lazily: it is optional and platform-specific)."""
    try:
        return importlib.import_module("quanser.hardware")
    except ImportError as err:
        raise ImportError(f"{INSTALL_HINT}\n(import failed: {err})") from err


def _u32(values):
    return np.array(values, dtype=np.uint32)


class QuanserBackend:
    """The Aero 2 pitch axis on a Quanser HIL card (see the module docstring).

    ``hil_module``: the ``quanser.hardware`` module or a stand-in with the same names (tests pass
    a fake that records the calls); None imports the real one at :meth:`open`.
    ``pitch_sign``: +1 if positive voltage on motor 0 raises the encoder's pitch, as the plant
    model assumes; check once with ``python -m aero_jax.hardware check``.
    """

    name = "quanser"

    def __init__(
        self,
        board_id: str = "0",
        board_type: str = BOARD_TYPE,
        watchdog_timeout: float = 0.5,
        pitch_sign: float = 1.0,
        hil_module=None,
        amp_fault_inputs=AMP_FAULT_INPUTS,
        require_expiration_states: bool = True,
    ):
        if not watchdog_timeout > 0:  # NaN too
            raise ValueError(
                "quanser: watchdog_timeout must be > 0 s (the watchdog is what keeps "
                "a dead host from leaving a motor driven)"
            )
        self.board_id = str(board_id)
        self.board_type = board_type
        self.watchdog_timeout = float(watchdog_timeout)
        self.pitch_sign = float(pitch_sign)
        self._hil = hil_module
        self.card = None
        self.watchdog_running = False
        self._enc_buf = np.zeros(1, dtype=np.int32)
        self._motors = _u32(MOTOR_CHANNELS)
        self._amps = _u32(AMPLIFIER_CHANNELS)
        self._pitch = _u32([PITCH_ENCODER])
        self.amp_fault_inputs = tuple(int(c) for c in amp_fault_inputs)
        self._faults = _u32(self.amp_fault_inputs)
        self._fault_buf = np.zeros(len(self.amp_fault_inputs), dtype=np.int8)
        self.amp_enabled = False
        self.require_expiration_states = bool(require_expiration_states)
        self.expiration_states_set = False
        self.left_to_expire = False
        """A stop failed in part and left the watchdog running: :meth:`close` waits for it to expire."""
        self.watchdog_expired = False
        """A reload found the watchdog expired: the stop clears it before its writes."""
        """Whether the card took the watchdog's expiration states at :meth:`open`."""

    # --- protocol -----------------------------------------------------------------------

    def open(self) -> None:
        hil = self._hil or import_hil()
        self._hil = hil
        card = self._hil_call("HIL()", hil.HIL)  # a HILError here (no driver) was a traceback
        self._hil_call("open", card.open, self.board_type, self.board_id)
        self.card = card
        # Start-up order (QUARC's, docs/hardware.md): the watchdog cleared before any write (an
        # expired one refuses them), 0 V, the enables as outputs and low, the pitch encoder
        # zeroed, the watchdog's expiration states; the amplifier is enabled only by enable().
        self._clear_watchdog()
        self._write(0.0)
        self._hil_call("set_digital_directions", card.set_digital_directions, None, 0, self._amps, 2)
        self._hil_call("write_digital", card.write_digital, self._amps, 2, np.array([0, 0], dtype=np.int8))
        self._hil_call("set_encoder_counts", card.set_encoder_counts, self._pitch, 1, np.zeros(1, dtype=np.int32))
        self._set_expiration_states()
        log.info(
            "quanser: opened %s %s; watchdog cleared, 0 V written, amplifiers off, pitch encoder zeroed, "
            "watchdog %.2f s configured",
            self.board_type,
            self.board_id,
            self.watchdog_timeout,
        )

    def enable(self) -> None:
        card = self._require_card()
        self._write(0.0)
        if self._hil_call("watchdog_is_expired", card.watchdog_is_expired):
            self._clear_watchdog()  # the card refuses output writes until an expiry is cleared
        self._hil_call("watchdog_start", card.watchdog_start, self.watchdog_timeout)
        self.watchdog_running = True
        self._hil_call("write_digital", card.write_digital, self._amps, 2, np.array([1, 1], dtype=np.int8))
        self.amp_enabled = True
        self._check_amplifier()

    def read(self) -> Reading:
        card = self._require_card()
        try:
            card.read_encoder(self._pitch, 1, self._enc_buf)
        except Exception as err:  # HILError and anything else: a failed read
            raise SensorReadError(f"quanser: read_encoder failed: {err}") from err
        stamp = time.perf_counter()
        if self.watchdog_running and not self._hil_call("watchdog_reload", card.watchdog_reload):
            self.watchdog_expired = True  # the card now refuses I/O until the watchdog is cleared
            raise WatchdogExpired("quanser: the HIL watchdog expired before it was reloaded")
        if self.amp_enabled:
            self._check_amplifier()
        counts = int(self._enc_buf[0])
        return Reading(
            pitch=self.pitch_sign * 2.0 * math.pi * counts / PITCH_COUNTS_PER_REV, stamp=stamp, counts=counts
        )

    def write_voltage(self, voltage: float) -> None:
        self._require_card()
        try:
            self._write(float(voltage))
        except HardwareFault:
            if float(voltage) != 0.0 or not self._clear_if_expired():
                raise
            # The stop after an expiry: the card holds its expiration states (0 V, amplifiers
            # off) and refuses writes until cleared; cleared, 0 V keeps it safe.
            self._write(0.0)

    def disable(self) -> None:
        """Amplifier off, then 0 V, each attempted whatever the one before did (off first: if the
        card stops answering after it, nothing drives the motors); then, only if both succeeded,
        the watchdog stopped. A stop that failed in part leaves the watchdog running: no read
        reloads it any more, so it expires within ``watchdog_timeout`` and the card drives its
        expiration states (0 V, amplifiers off). Stopping it then (as this did) left +3 V and the
        enables on with nothing left to cut them. Raises :class:`HardwareFault` naming the steps
        that failed."""
        card = self._require_card()
        failed = []
        self.amp_enabled = False
        try:  # an expired watchdog refuses every write until cleared (its outputs are safe meanwhile)
            self._clear_if_expired()
        except Exception as err:
            failed.append(f"watchdog clear: {err!r}")
        steps = [
            ("amplifier off", lambda: card.write_digital(self._amps, 2, np.array([0, 0], dtype=np.int8))),
            ("0 V", lambda: self._write(0.0)),
        ]
        for name, fn in steps:
            try:
                fn()
            except Exception as err:  # keep going: every step may still help
                failed.append(f"{name}: {err!r}")
        if self.watchdog_running and not failed:
            try:
                card.watchdog_stop()
                self.watchdog_running = False
            except Exception as err:  # it expires on its own: it guards 0 V and the amplifier off
                failed.append(f"watchdog stop: {err!r}")
        if failed:
            self.left_to_expire = self.watchdog_running
            note = (
                f"; the watchdog is left running, to expire within {self.watchdog_timeout:g} s"
                if self.watchdog_running
                else ""
            )
            raise HardwareFault(f"quanser: disable failed in part ({'; '.join(failed)}){note}")

    def close(self) -> None:
        card, self.card = self.card, None
        if card is None:
            return
        if self.left_to_expire:
            # A stop that failed in part left the watchdog to cut the drive: let it expire (no
            # read reloads it) before the card is closed, whatever closing does to it.
            time.sleep(self.watchdog_timeout * 1.2 + 0.05)
            self.left_to_expire = False
            self.watchdog_running = False
        # We create no task (immediate I/O), but a task left by another program would keep the
        # card busy: stop and delete all before closing, as Quanser's shutdown order says.
        for name in ("task_stop_all", "task_delete_all"):
            fn = getattr(card, name, None)
            if fn is not None:
                try:
                    fn()
                except Exception as err:  # keep going: closing the card matters more
                    log.warning("quanser: %s failed during close: %s", name, err)
        self._hil_call("close", card.close)

    # --- internals ----------------------------------------------------------------------

    def _check_amplifier(self):
        """Read back the amplifier fault inputs; raise :class:`AmplifierFault` on a fault."""
        if not self.amp_fault_inputs:
            return
        try:
            self.card.read_digital(self._faults, len(self.amp_fault_inputs), self._fault_buf)
        except Exception as err:
            raise AmplifierFault(
                f"quanser: reading the amplifier fault inputs {list(self.amp_fault_inputs)} "
                f"failed ({err}); if this card has no such inputs, pass "
                f"--amp-fault-inputs none"
            ) from err
        bad = [c for c, v in zip(self.amp_fault_inputs, self._fault_buf.tolist()) if v]
        if bad:
            raise AmplifierFault(f"quanser: the amplifier reports a fault (digital inputs {bad} high)")

    def _require_card(self):
        if self.card is None:
            raise HardwareFault("quanser: the card is not open")
        return self.card

    def _write(self, voltage):
        # The motors act in opposition: motor 0 gets +V, motor 1 gets -V (docs/hardware.md).
        self._hil_call(
            "write_analog", self.card.write_analog, self._motors, 2, np.array([voltage, -voltage], dtype=np.float64)
        )

    def _hil_call(self, what, fn, *args):
        """``fn(*args)``; any failure (``HILError``: a USB unplug, an expired watchdog, ...) becomes
        a :class:`HardwareFault` naming the call, so that the command stops with its one line."""
        try:
            return fn(*args)
        except HardwareFault:
            raise
        except Exception as err:
            raise HardwareFault(f"quanser: {what} failed: {type(err).__name__}: {err}") from err

    def _clear_watchdog(self):
        """``watchdog_clear``, as QUARC calls it right after opening the card; an error is ignored
        when the watchdog is not expired (QUARC ignores QERR_HIL_WATCHDOG_CLEAR: nothing to clear)."""
        card = self.card
        try:
            card.watchdog_clear()
        except Exception as err:
            if self._hil_call("watchdog_is_expired", card.watchdog_is_expired):
                raise HardwareFault(
                    f"quanser: the HIL watchdog has expired (a run before this one was killed or "
                    f"hung) and watchdog_clear failed ({err}): the card refuses every output until "
                    f"it is cleared; unplug and replug the Aero 2"
                ) from err

    def _clear_if_expired(self) -> bool:
        """Clear the watchdog if it has expired (a failed reload said so, or the card does);
        whether it was."""
        expired = self.watchdog_expired or bool(self._hil_call("watchdog_is_expired", self.card.watchdog_is_expired))
        if expired:
            self._clear_watchdog()
            self.watchdog_expired = False
        return expired

    def _set_expiration_states(self):
        """The watchdog's expiration states: both motors 0 V, both amplifier enables low. Quanser
        warns that not every card lets them be configured (docs/hardware.md); a refusal ends the
        start-up unless ``require_expiration_states`` is False."""
        card, hil = self.card, self._hil
        low = getattr(getattr(hil, "DigitalState", None), "LOW", 0)
        try:
            card.watchdog_set_analog_expiration_state(self._motors, 2, np.zeros(2, dtype=np.float64))
            card.watchdog_set_digital_expiration_state(self._amps, 2, np.array([low, low], dtype=np.int32))
            self.expiration_states_set = True
        except Exception as err:
            if self.require_expiration_states:
                raise HardwareFault(
                    f"quanser: the card refused the watchdog's expiration states ({type(err).__name__}: {err}): "
                    f"on an expired watchdog it would not be known to cut the drive; nothing was driven. Pass "
                    f"--watchdog-states card-default to run with the card's own expiry behaviour "
                    f"(docs/hardware.md)"
                ) from err
            log.warning(
                "quanser: the card refused the watchdog's expiration states (%s); running with its own "
                "expiry behaviour (--watchdog-states card-default)",
                err,
            )
