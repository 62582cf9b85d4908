"""CiA 402 power drive state machine of one joint drive, cyclic synchronous torque.

Plain code: no transport, no clock. ``CiA402Drive.step(t, inputs)`` is one
cycle of the drive's firmware: it takes the controlword, target torque, mode of
operation, measured velocity and the times of the last RPDO and master
heartbeat (all handed in), runs the state machine and the monitors, and returns
the statusword, the torque applied to the joint and any EMCY to send.

Units are the object dictionary's (bus_schemas/cia402_drive.eds): torque in per
mille of rated torque, velocity in encoder increments per second. Calling
``step`` more often than once per SYNC is harmless: commands are levels (only
the fault reset acts on an edge) and the monitors fire once per stale stamp.

What this drive does, chosen where CiA 402 leaves room (see CAN.md):
- Torque only in Operation enabled with modes of operation 10 (CST), limited to
  +/-max torque (0x6072); statusword bit 11 (internal limit active) while
  limited, bit 12 (drive follows the command value) in OE + CST, bit 10 (target
  reached) when the applied torque equals the target (OE + CST, not limited) or
  when a quick stop has reached standstill; bit 9 (remote) always set.
- Quick stop (0x605A): 0 = torque off at once, then Switch on disabled; 1, 2
  = brake with a velocity damping torque, 3, 4 = brake with max torque, until
  standstill, then Switch on disabled; 5..8 = the same but stay in Quick stop
  active (re-enable with Enable operation, transition 16).
- Fault reaction (0x605E): 0 = torque off at once (motor free); 1, 2 = damping
  brake, 3, 4 = max-torque brake until standstill or ``brake_timeout_s``, then
  Fault with torque off.
- RPDO deadline monitoring: a stamp older than ``rpdo_timeout_s`` raises fault
  0x8250 (in every state but Not ready, Fault reaction active and Fault).
- Heartbeat consumer: a master heartbeat older than ``heartbeat_consumer_s``
  acts per the abort connection option (0x6007): 0 nothing, 1 fault 0x8130,
  2 disable voltage, 3 quick stop.
- A fault reset (rising edge of controlword bit 7) leaves Fault to Switch on
  disabled and reports EMCY 0x0000; re-enabling then takes shutdown, switch on
  and enable operation as usual.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bus_schemas import drive_profile
from bus_schemas.drive_profile import Cia402State as S
from services.checks import require_finite_non_negative

# The states as module globals: the cycle reads them many times, and Python 3.11
# finds an enum member on its class much more slowly than a global.
NOT_READY_TO_SWITCH_ON = S.NOT_READY_TO_SWITCH_ON
SWITCH_ON_DISABLED = S.SWITCH_ON_DISABLED
READY_TO_SWITCH_ON = S.READY_TO_SWITCH_ON
SWITCHED_ON = S.SWITCHED_ON
OPERATION_ENABLED = S.OPERATION_ENABLED
QUICK_STOP_ACTIVE = S.QUICK_STOP_ACTIVE
FAULT_REACTION_ACTIVE = S.FAULT_REACTION_ACTIVE
FAULT = S.FAULT

_EPS = 1e-9


@dataclass
class DriveParameters:
    """Drive parameters; most mirror an object of the EDS (given in brackets)."""

    rated_torque_mnm: int = drive_profile.RATED_TORQUE_MNM  # (0x6076)
    max_torque_permille: int = drive_profile.MAX_TORQUE_PERMILLE  # (0x6072)
    counts_per_rev: int = drive_profile.COUNTS_PER_REV  # (0x608F)
    quick_stop_option: int = 2  # (0x605A)
    fault_reaction_option: int = 0  # (0x605E)
    abort_connection_option: int = 1  # (0x6007)
    rpdo_timeout_s: float = drive_profile.RPDO_TIMEOUT_MS / 1000.0  # (0x1400 sub5); 0 = off
    heartbeat_consumer_s: float = 0.0  # (0x1016 sub1 time); 0 = off
    brake_damping_nm_s_per_rad: float = 2.0  # braking torque = -d * velocity
    standstill_rad_s: float = 0.01  # |velocity| below which a stop is complete
    brake_timeout_s: float = 1.0  # a braking stop ends after this at the latest

    def validate(self) -> None:
        if not 0 < self.rated_torque_mnm <= 0xFFFFFFFF:
            raise ValueError(f"rated_torque_mnm must be > 0, got {self.rated_torque_mnm}")
        if not 0 <= self.max_torque_permille <= drive_profile.UINT16_MAX:
            raise ValueError(
                f"max_torque_permille must be 0..65535, got {self.max_torque_permille}"
            )
        if self.counts_per_rev < 1:
            raise ValueError(f"counts_per_rev must be >= 1, got {self.counts_per_rev}")
        if not 0 <= self.quick_stop_option <= 8:
            raise ValueError(f"quick_stop_option must be 0..8, got {self.quick_stop_option}")
        if not 0 <= self.fault_reaction_option <= 4:
            raise ValueError(
                f"fault_reaction_option must be 0..4, got {self.fault_reaction_option}"
            )
        if not 0 <= self.abort_connection_option <= 3:
            raise ValueError(
                f"abort_connection_option must be 0..3, got {self.abort_connection_option}"
            )
        require_finite_non_negative(
            self,
            (
                "rpdo_timeout_s",
                "heartbeat_consumer_s",
                "brake_damping_nm_s_per_rad",
                "standstill_rad_s",
                "brake_timeout_s",
            ),
        )


# Not frozen: made twice a cycle, and a frozen one's __init__ sets each field through
# object.__setattr__, which is slower (bench/README.md).
@dataclass(slots=True)
class DriveInputs:
    """What the drive's firmware sees in one cycle."""

    controlword: int = 0
    target_torque: int = 0  # per mille of rated torque (0x6071)
    modes_of_operation: int = drive_profile.MODE_CST  # (0x6060)
    velocity: int = 0  # increments per second (0x606C), for braking and standstill
    last_rpdo_t: float | None = None  # s; None = deadline monitoring not (yet) active
    last_heartbeat_t: float | None = None  # s, of the monitored master; None = not active


@dataclass(frozen=True)
class Emcy:
    """One emergency message to send: code, error register, 5 manufacturer bytes."""

    code: int
    register: int
    data: bytes = bytes(5)


@dataclass(slots=True)  # not frozen, as DriveInputs
class DriveOutputs:
    t: float
    state: S
    statusword: int
    modes_of_operation_display: int
    torque: int  # per mille, applied to the joint (0x6074 demand = 0x6077 actual here)
    torque_nm: float
    limited: bool  # target torque clipped to max torque
    error_code: int  # 0x603F
    error_register: int  # 0x1001
    emcy: tuple[Emcy, ...] = ()  # raised in this step, to send in order


@dataclass
class _Fault:
    code: int
    info: int = 0


@dataclass
class _Pending:
    faults: list[_Fault] = field(default_factory=list)
    disable_voltage: bool = False
    quick_stop: bool = False


_STATE_BITS = {
    NOT_READY_TO_SWITCH_ON: 0x0000,
    SWITCH_ON_DISABLED: drive_profile.SW_SWITCH_ON_DISABLED,
    READY_TO_SWITCH_ON: drive_profile.SW_READY_TO_SWITCH_ON
    | drive_profile.SW_QUICK_STOP
    | drive_profile.SW_VOLTAGE_ENABLED,
    SWITCHED_ON: drive_profile.SW_READY_TO_SWITCH_ON
    | drive_profile.SW_SWITCHED_ON
    | drive_profile.SW_QUICK_STOP
    | drive_profile.SW_VOLTAGE_ENABLED,
    OPERATION_ENABLED: drive_profile.SW_READY_TO_SWITCH_ON
    | drive_profile.SW_SWITCHED_ON
    | drive_profile.SW_OPERATION_ENABLED
    | drive_profile.SW_QUICK_STOP
    | drive_profile.SW_VOLTAGE_ENABLED,
    QUICK_STOP_ACTIVE: drive_profile.SW_READY_TO_SWITCH_ON
    | drive_profile.SW_SWITCHED_ON
    | drive_profile.SW_OPERATION_ENABLED
    | drive_profile.SW_VOLTAGE_ENABLED,
    FAULT_REACTION_ACTIVE: drive_profile.SW_READY_TO_SWITCH_ON
    | drive_profile.SW_SWITCHED_ON
    | drive_profile.SW_OPERATION_ENABLED
    | drive_profile.SW_FAULT,
    FAULT: drive_profile.SW_FAULT,
}

# Controlword commands, decoded from bits 0..3 (bit 7 handled separately).
_DISABLE_VOLTAGE, _QUICK_STOP, _SHUTDOWN, _SWITCH_ON, _ENABLE = range(5)


def decode_command(controlword: int) -> int:
    """The state machine command of a controlword's bits 0..3 (bit 7 not considered)."""
    if not controlword & drive_profile.CW_ENABLE_VOLTAGE:
        return _DISABLE_VOLTAGE
    if not controlword & drive_profile.CW_QUICK_STOP:
        return _QUICK_STOP
    if not controlword & drive_profile.CW_SWITCH_ON:
        return _SHUTDOWN
    if not controlword & drive_profile.CW_ENABLE_OPERATION:
        return _SWITCH_ON  # = disable operation from Operation enabled
    return _ENABLE


def statusword_for(state: S) -> int:
    """The statusword's state bits plus bit 9 (remote) for a state."""
    return _STATE_BITS[state] | drive_profile.SW_REMOTE


class CiA402Drive:
    """One CiA 402 drive in cyclic synchronous torque mode."""

    HISTORY_LENGTH = 8  # entries of the pre-defined error field (0x1003)

    def __init__(self, params: DriveParameters | None = None):
        self.params = params if params is not None else DriveParameters()
        self.params.validate()
        self.reset()

    def reset(self) -> None:
        """Power on / NMT reset node: Not ready to switch on, no error, history cleared."""
        self.state = NOT_READY_TO_SWITCH_ON
        self.error_code = 0
        self.error_register = 0
        self.error_history: list[int] = []  # newest first: code | info << 16
        self._prev_controlword = 0
        self._pending = _Pending()
        self._rpdo_stamp_faulted: float | None = None
        self._hb_stamp_reported: float | None = None
        self._brake_start: float | None = None
        self._stopped = False  # quick stop reached standstill
        self.outputs = DriveOutputs(
            t=0.0,
            state=self.state,
            statusword=statusword_for(self.state),
            modes_of_operation_display=drive_profile.MODE_CST,
            torque=0,
            torque_nm=0.0,
            limited=False,
            error_code=0,
            error_register=0,
        )

    # --- events handed in between steps ---------------------------------------------------

    def raise_fault(self, code: int, info: int = 0) -> None:
        """Report an error (e.g. 0x8250 RPDO timeout): the next step enters the fault reaction."""
        if not 0 < code <= 0xFFFF:
            raise ValueError(f"error code must be 0x0001..0xFFFF, got {code:#x}")
        self._pending.faults.append(_Fault(code, info))

    def abort_connection(self, code: int, info: int = 0) -> None:
        """A lost connection (heartbeat, NMT stop, ...): act per 0x6007 at the next step."""
        option = self.params.abort_connection_option
        if option == 1:
            self.raise_fault(code, info)
        elif option == 2:
            self._pending.disable_voltage = True
        elif option == 3:
            self._pending.quick_stop = True

    # --- one cycle ---------------------------------------------------------------------------

    def step(self, t: float, inputs: DriveInputs) -> DriveOutputs:
        p = self.params
        emcy: list[Emcy] = []
        velocity_rad_s = drive_profile.counts_s_to_rad_s(inputs.velocity, p.counts_per_rev)

        if self.state == NOT_READY_TO_SWITCH_ON:
            self.state = SWITCH_ON_DISABLED  # transition 1: initialisation done

        self._monitor(t, inputs)
        pending = self._pending
        if pending.faults or pending.disable_voltage or pending.quick_stop:
            self._pending = _Pending()
        for fault in pending.faults:
            emcy.append(self._enter_fault(t, fault))

        cw = inputs.controlword & 0xFFFF
        rising_reset = bool(cw & drive_profile.CW_FAULT_RESET) and not (
            self._prev_controlword & drive_profile.CW_FAULT_RESET
        )
        self._prev_controlword = cw
        if self.state == FAULT and rising_reset:
            self.state = SWITCH_ON_DISABLED  # transition 15
            self.error_code = 0
            self.error_register = 0
            emcy.append(Emcy(drive_profile.EMCY_ERROR_RESET, 0, bytes(5)))
        elif self.state not in (FAULT, FAULT_REACTION_ACTIVE):
            command = decode_command(cw)
            if pending.disable_voltage:
                command = _DISABLE_VOLTAGE
            elif pending.quick_stop and command != _DISABLE_VOLTAGE:
                command = _QUICK_STOP
            self._transition(t, command)

        torque, limited, target_reached = self._torque(t, inputs, velocity_rad_s)
        mode = inputs.modes_of_operation
        sw = statusword_for(self.state)
        if self.state == OPERATION_ENABLED and mode == drive_profile.MODE_CST:
            sw |= drive_profile.SW_CST_FOLLOWS_COMMAND
        if limited:
            sw |= drive_profile.SW_INTERNAL_LIMIT
        if target_reached:
            sw |= drive_profile.SW_TARGET_REACHED
        torque_nm = drive_profile.permille_to_torque_nm(torque, p.rated_torque_mnm / 1000.0)
        self.outputs = DriveOutputs(
            t=t,
            state=self.state,
            statusword=sw,
            modes_of_operation_display=mode,
            torque=torque,
            torque_nm=torque_nm,
            limited=limited,
            error_code=self.error_code,
            error_register=self.error_register,
            emcy=tuple(emcy),
        )
        return self.outputs

    # --- internals ---------------------------------------------------------------------------

    def _monitor(self, t: float, inputs: DriveInputs) -> None:
        p = self.params
        watching = self.state not in (NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE, FAULT)
        stamp = inputs.last_rpdo_t
        if (
            watching
            and p.rpdo_timeout_s > 0
            and stamp is not None
            and stamp != self._rpdo_stamp_faulted
            and t - stamp > p.rpdo_timeout_s + _EPS
        ):
            self._rpdo_stamp_faulted = stamp
            self.raise_fault(drive_profile.EMCY_RPDO_TIMEOUT, round((t - stamp) * 1000.0))
        stamp = inputs.last_heartbeat_t
        if (
            p.heartbeat_consumer_s > 0
            and stamp is not None
            and stamp != self._hb_stamp_reported
            and t - stamp > p.heartbeat_consumer_s + _EPS
        ):
            self._hb_stamp_reported = stamp
            if watching:
                self.abort_connection(drive_profile.EMCY_HEARTBEAT, round((t - stamp) * 1000.0))

    def _enter_fault(self, t: float, fault: _Fault) -> Emcy:
        before = self.state
        register = drive_profile.error_register_for(fault.code)
        self.error_history.insert(0, (fault.code & 0xFFFF) | ((fault.info & 0xFFFF) << 16))
        del self.error_history[self.HISTORY_LENGTH :]
        if self.state not in (FAULT, FAULT_REACTION_ACTIVE):
            self.state = FAULT_REACTION_ACTIVE  # transition 13
            self.error_code = fault.code
            self._brake_start = t
        self.error_register |= register
        data = drive_profile.emcy_manufacturer_data(before, fault.info)
        return Emcy(fault.code, self.error_register, data)

    def _transition(self, t: float, command: int) -> None:
        state = self.state
        if state == SWITCH_ON_DISABLED:
            if command == _SHUTDOWN:
                self.state = READY_TO_SWITCH_ON  # 2
        elif state == READY_TO_SWITCH_ON:
            if command == _SWITCH_ON:
                self.state = SWITCHED_ON  # 3
            elif command == _ENABLE:
                self.state = OPERATION_ENABLED  # 3 + 4
            elif command in (_DISABLE_VOLTAGE, _QUICK_STOP):
                self.state = SWITCH_ON_DISABLED  # 7
        elif state == SWITCHED_ON:
            if command == _ENABLE:
                self.state = OPERATION_ENABLED  # 4
            elif command == _SHUTDOWN:
                self.state = READY_TO_SWITCH_ON  # 6
            elif command in (_DISABLE_VOLTAGE, _QUICK_STOP):
                self.state = SWITCH_ON_DISABLED  # 10
        elif state == OPERATION_ENABLED:
            if command == _SWITCH_ON:
                self.state = SWITCHED_ON  # 5
            elif command == _SHUTDOWN:
                self.state = READY_TO_SWITCH_ON  # 8
            elif command == _DISABLE_VOLTAGE:
                self.state = SWITCH_ON_DISABLED  # 9
            elif command == _QUICK_STOP:
                self.state = QUICK_STOP_ACTIVE  # 11
                self._brake_start = t
                self._stopped = False
        elif state == QUICK_STOP_ACTIVE:
            if command == _DISABLE_VOLTAGE:
                self.state = SWITCH_ON_DISABLED  # 12
            elif command == _ENABLE and self.params.quick_stop_option >= 5:
                self.state = OPERATION_ENABLED  # 16

    def _brake(self, option: int, velocity_rad_s: float) -> int:
        """Braking torque (per mille) of a stop option: 1, 2, 5, 6 damping; 3, 4, 7, 8 max."""
        p = self.params
        limit = p.max_torque_permille
        if option in (3, 4, 7, 8):
            demand = -math.copysign(limit, velocity_rad_s) if velocity_rad_s else 0.0
        else:
            nm = -p.brake_damping_nm_s_per_rad * velocity_rad_s
            demand = nm * 1e6 / p.rated_torque_mnm
        return drive_profile.saturate(
            drive_profile.round_saturate(demand, drive_profile.INT16_MIN, drive_profile.INT16_MAX),
            -limit,
            limit,
        )

    def _torque(
        self, t: float, inputs: DriveInputs, velocity_rad_s: float
    ) -> tuple[int, bool, bool]:
        """(torque per mille, limited, target reached) for the state after the transitions."""
        p = self.params
        standstill = abs(velocity_rad_s) <= p.standstill_rad_s
        if self.state == OPERATION_ENABLED:
            if inputs.modes_of_operation != drive_profile.MODE_CST:
                return 0, False, False
            target = drive_profile.saturate(
                int(inputs.target_torque), drive_profile.INT16_MIN, drive_profile.INT16_MAX
            )
            limit = p.max_torque_permille
            torque = drive_profile.saturate(target, -limit, limit)
            return torque, torque != target, torque == target
        if self.state == QUICK_STOP_ACTIVE:
            option = p.quick_stop_option
            timed_out = self._brake_start is not None and t - self._brake_start >= p.brake_timeout_s
            if option == 0 or self._stopped or standstill or timed_out:
                self._stopped = True
                if option <= 4:
                    self.state = SWITCH_ON_DISABLED  # 12: quick stop completed
                    return 0, False, False
                return 0, False, True
            return self._brake(option, velocity_rad_s), False, False
        if self.state == FAULT_REACTION_ACTIVE:
            option = p.fault_reaction_option
            timed_out = self._brake_start is not None and t - self._brake_start >= p.brake_timeout_s
            if option == 0 or standstill or timed_out:
                self.state = FAULT  # 14: fault reaction completed
                return 0, False, False
            return self._brake(option, velocity_rad_s), False, False
        return 0, False, False
