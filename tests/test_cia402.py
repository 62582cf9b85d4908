"""The CiA 402 drive model alone: state machine, statusword, torque, faults. No bus."""

from __future__ import annotations

import pytest

from bus_schemas import drive_profile
from bus_schemas.drive_profile import Cia402State as S
from services.drive.cia402 import (
    CiA402Drive,
    DriveInputs,
    DriveParameters,
    decode_command,
    statusword_for,
)

SHUTDOWN, SWITCH_ON, ENABLE = (
    drive_profile.CMD_SHUTDOWN,
    drive_profile.CMD_SWITCH_ON,
    drive_profile.CMD_ENABLE_OPERATION,
)
DISABLE_VOLTAGE, QUICK_STOP, RESET = (
    drive_profile.CMD_DISABLE_VOLTAGE,
    drive_profile.CMD_QUICK_STOP,
    drive_profile.CMD_FAULT_RESET,
)


class Driver:
    """Steps a drive at 1 kHz with fresh RPDO stamps unless told otherwise."""

    def __init__(self, drive: CiA402Drive | None = None):
        self.drive = drive or CiA402Drive()
        self.t = 0.0
        self.last_rpdo_t: float | None = None

    def step(
        self,
        cw: int,
        torque: int = 0,
        *,
        mode: int = drive_profile.MODE_CST,
        velocity: int = 0,
        rpdo: bool = True,
        heartbeat_t: float | None = None,
        dt: float = 1e-3,
    ):
        self.t += dt
        if rpdo:
            self.last_rpdo_t = self.t
        return self.drive.step(
            self.t,
            DriveInputs(
                controlword=cw,
                target_torque=torque,
                modes_of_operation=mode,
                velocity=velocity,
                last_rpdo_t=self.last_rpdo_t,
                last_heartbeat_t=heartbeat_t,
            ),
        )

    def enable(self):
        for cw in (SHUTDOWN, SWITCH_ON, ENABLE):
            out = self.step(cw)
        assert out.state == S.OPERATION_ENABLED
        return out


def pattern(state: S) -> tuple[int, int]:
    return drive_profile.STATE_PATTERNS[state]


def shows(statusword: int, state: S) -> bool:
    mask, value = pattern(state)
    return statusword & mask == value


# --- statusword patterns ---------------------------------------------------------------------


@pytest.mark.parametrize("state", list(S))
def test_statusword_of_each_state_decodes_to_that_state(state):
    sw = statusword_for(state)
    assert drive_profile.state_from_statusword(sw) == state
    assert sw & drive_profile.SW_REMOTE


def test_statusword_reference_values():
    # The values a CiA 402 master expects to see (bit 9 remote set here).
    assert statusword_for(S.SWITCH_ON_DISABLED) == 0x0240
    assert statusword_for(S.READY_TO_SWITCH_ON) == 0x0231
    assert statusword_for(S.SWITCHED_ON) == 0x0233
    assert statusword_for(S.OPERATION_ENABLED) == 0x0237
    assert statusword_for(S.QUICK_STOP_ACTIVE) == 0x0217
    assert statusword_for(S.FAULT_REACTION_ACTIVE) == 0x020F
    assert statusword_for(S.FAULT) == 0x0208
    assert drive_profile.state_from_statusword(0x0001) is None  # not a valid pattern


@pytest.mark.parametrize(
    ("cw", "command"),
    [
        (0x0000, 0),
        (0x0001, 0),
        (0x0004, 0),  # disable voltage: bit 1 clear
        (0x0002, 1),
        (0x000B, 1),  # quick stop: bit 1 set, bit 2 clear
        (0x0006, 2),
        (0x000E, 2),  # shutdown
        (0x0007, 3),  # switch on / disable operation
        (0x000F, 4),  # enable operation
    ],
)
def test_controlword_command_coding(cw, command):
    assert decode_command(cw) == command


# --- state machine transitions -----------------------------------------------------------------


def test_power_on_then_switch_on_disabled():
    d = Driver()
    assert d.drive.outputs.state == S.NOT_READY_TO_SWITCH_ON
    assert shows(d.drive.outputs.statusword, S.NOT_READY_TO_SWITCH_ON)
    out = d.step(0)
    assert out.state == S.SWITCH_ON_DISABLED  # transition 1
    assert shows(out.statusword, S.SWITCH_ON_DISABLED)


def test_enable_sequence_and_statuswords():
    d = Driver()
    d.step(0)
    out = d.step(SHUTDOWN)  # 2
    assert out.state == S.READY_TO_SWITCH_ON and shows(out.statusword, S.READY_TO_SWITCH_ON)
    out = d.step(SWITCH_ON)  # 3
    assert out.state == S.SWITCHED_ON and shows(out.statusword, S.SWITCHED_ON)
    out = d.step(ENABLE, 100)  # 4
    assert out.state == S.OPERATION_ENABLED and shows(out.statusword, S.OPERATION_ENABLED)
    assert out.statusword & drive_profile.SW_CST_FOLLOWS_COMMAND
    assert out.statusword & drive_profile.SW_TARGET_REACHED
    assert out.torque == 100


def test_switch_on_and_enable_in_one_command():
    d = Driver()
    d.step(SHUTDOWN)
    assert d.step(ENABLE).state == S.OPERATION_ENABLED  # 3 + 4


def test_switch_on_disabled_needs_shutdown_first():
    d = Driver()
    d.step(0)
    assert d.step(SWITCH_ON).state == S.SWITCH_ON_DISABLED
    assert d.step(ENABLE).state == S.SWITCH_ON_DISABLED


@pytest.mark.parametrize(
    ("cw", "state"),
    [
        (drive_profile.CMD_DISABLE_OPERATION, S.SWITCHED_ON),  # 5
        (SHUTDOWN, S.READY_TO_SWITCH_ON),  # 8
        (DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 9
        (
            RESET,
            S.SWITCH_ON_DISABLED,
        ),  # bit 7 outside Fault: bits 0..3 still count (disable voltage)
    ],
)
def test_leaving_operation_enabled(cw, state):
    d = Driver()
    d.enable()
    out = d.step(cw, 500)
    assert out.state == state
    assert out.torque == 0


@pytest.mark.parametrize("cw", [DISABLE_VOLTAGE, QUICK_STOP])
def test_disable_voltage_or_quick_stop_from_ready_and_switched_on(cw):
    d = Driver()
    d.step(SHUTDOWN)
    assert d.step(cw).state == S.SWITCH_ON_DISABLED  # 7
    d.step(SHUTDOWN)
    d.step(SWITCH_ON)
    assert d.step(cw).state == S.SWITCH_ON_DISABLED  # 10
    d.step(SHUTDOWN)
    d.step(SWITCH_ON)
    assert d.step(SHUTDOWN).state == S.READY_TO_SWITCH_ON  # 6


# --- torque ------------------------------------------------------------------------------------


def test_torque_only_in_operation_enabled():
    d = Driver()
    assert d.step(SHUTDOWN, 500).torque == 0
    assert d.step(SWITCH_ON, 500).torque == 0
    out = d.step(ENABLE, 500)
    assert out.torque == 500
    assert out.torque_nm == pytest.approx(500 * 0.0061)


def test_torque_only_in_cst_mode():
    d = Driver()
    d.enable()
    out = d.step(ENABLE, 500, mode=0)
    assert out.state == S.OPERATION_ENABLED
    assert out.torque == 0
    assert not out.statusword & drive_profile.SW_CST_FOLLOWS_COMMAND
    assert out.modes_of_operation_display == 0
    assert d.step(ENABLE, 500).torque == 500


@pytest.mark.parametrize(
    ("target", "applied"),
    [
        (2000, 2000),
        (2001, 2000),
        (32767, 2000),
        (-2001, -2000),
        (-32768, -2000),
    ],
)
def test_torque_saturates_to_max_torque(target, applied):
    d = Driver()
    d.enable()
    out = d.step(ENABLE, target)
    assert out.torque == applied
    assert out.limited == (target != applied)
    assert bool(out.statusword & drive_profile.SW_INTERNAL_LIMIT) == out.limited
    assert bool(out.statusword & drive_profile.SW_TARGET_REACHED) == (not out.limited)


def test_max_torque_is_12_2_nm():
    d = Driver()
    d.enable()
    assert d.step(ENABLE, 30000).torque_nm == pytest.approx(12.2)


def test_max_torque_parameter():
    d = Driver(CiA402Drive(DriveParameters(max_torque_permille=1000)))
    d.enable()
    assert d.step(ENABLE, 1500).torque == 1000


# --- quick stop --------------------------------------------------------------------------------


def fast(rad_s: float) -> int:
    return drive_profile.rad_s_to_counts_s(rad_s)


def test_quick_stop_brakes_then_switch_on_disabled():
    d = Driver()  # quick stop option 2 (default)
    d.enable()
    out = d.step(QUICK_STOP, 1000, velocity=fast(1.0))  # 11
    assert out.state == S.QUICK_STOP_ACTIVE and shows(out.statusword, S.QUICK_STOP_ACTIVE)
    assert not out.statusword & drive_profile.SW_QUICK_STOP
    assert out.torque < 0  # braking against the motion, not the target torque
    assert out.torque_nm == pytest.approx(-2.0, abs=0.01)  # damping 2 N m s/rad * 1 rad/s
    out = d.step(ENABLE, 1000, velocity=fast(0.5))  # no transition 16 with option 2
    assert out.state == S.QUICK_STOP_ACTIVE
    out = d.step(QUICK_STOP, velocity=0)
    assert out.state == S.SWITCH_ON_DISABLED  # 12: stop completed
    assert out.torque == 0


def test_quick_stop_option_0_switches_off_at_once():
    d = Driver(CiA402Drive(DriveParameters(quick_stop_option=0)))
    d.enable()
    out = d.step(QUICK_STOP, 1000, velocity=fast(1.0))
    assert out.state == S.SWITCH_ON_DISABLED
    assert out.torque == 0


def test_quick_stop_option_6_stays_and_can_reenable():
    d = Driver(CiA402Drive(DriveParameters(quick_stop_option=6)))
    d.enable()
    d.step(QUICK_STOP, velocity=fast(1.0))
    out = d.step(QUICK_STOP, velocity=0)
    assert out.state == S.QUICK_STOP_ACTIVE
    assert out.statusword & drive_profile.SW_TARGET_REACHED  # standstill reached
    assert out.torque == 0
    assert d.step(ENABLE, 300).state == S.OPERATION_ENABLED  # 16


def test_quick_stop_max_torque_brake_is_limited():
    d = Driver(CiA402Drive(DriveParameters(quick_stop_option=3)))
    d.enable()
    out = d.step(QUICK_STOP, velocity=fast(-5.0))
    assert out.torque == 2000


def test_quick_stop_ends_after_brake_timeout():
    d = Driver(CiA402Drive(DriveParameters(brake_timeout_s=0.01)))
    d.enable()
    for _ in range(10):
        out = d.step(QUICK_STOP, velocity=fast(1.0))
    assert out.state == S.QUICK_STOP_ACTIVE
    assert d.step(QUICK_STOP, velocity=fast(1.0)).state == S.SWITCH_ON_DISABLED


# --- faults ------------------------------------------------------------------------------------


def test_rpdo_timeout_faults_with_emcy_and_torque_off():
    d = Driver()
    d.enable()
    out = d.step(ENABLE, 800)
    assert out.torque == 800
    for _ in range(3):  # 3 ms without RPDO: still tolerated
        out = d.step(ENABLE, 800, rpdo=False)
        assert out.state == S.OPERATION_ENABLED
        assert not out.emcy
    out = d.step(ENABLE, 800, rpdo=False)  # 4 ms > 3 ms
    assert out.state == S.FAULT  # fault reaction 0: through Fault reaction active at once
    assert shows(out.statusword, S.FAULT)
    assert out.torque == 0
    assert out.error_code == drive_profile.EMCY_RPDO_TIMEOUT
    assert out.error_register == drive_profile.ERR_REG_GENERIC | drive_profile.ERR_REG_COMMUNICATION
    (emcy,) = out.emcy
    assert emcy.code == 0x8250
    assert emcy.register == 0x11
    assert emcy.data == drive_profile.emcy_manufacturer_data(S.OPERATION_ENABLED, 4)
    assert d.drive.error_history == [0x8250 | (4 << 16)]
    # The EMCY is reported once; torque stays off.
    out = d.step(ENABLE, 800, rpdo=False)
    assert not out.emcy and out.torque == 0 and out.state == S.FAULT


def test_fault_is_left_only_through_reset_and_the_state_machine():
    d = Driver()
    d.enable()
    d.step(ENABLE, 800, rpdo=False, dt=0.004)
    assert d.drive.state == S.FAULT
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE):  # RPDOs flow again, but no reset yet
        out = d.step(cw, 800)
        assert out.state == S.FAULT and out.torque == 0
    out = d.step(RESET)  # rising edge of bit 7: 15
    assert out.state == S.SWITCH_ON_DISABLED
    assert out.error_code == 0 and out.error_register == 0
    assert [e.code for e in out.emcy] == [drive_profile.EMCY_ERROR_RESET]
    assert d.step(ENABLE, 800).state == S.SWITCH_ON_DISABLED  # needs shutdown first
    d.step(SHUTDOWN)
    d.step(SWITCH_ON)
    out = d.step(ENABLE, 800)
    assert out.state == S.OPERATION_ENABLED and out.torque == 800


def test_fault_reset_acts_on_the_rising_edge_only():
    d = Driver()
    d.step(RESET)  # bit 7 already high when the fault comes
    d.drive.raise_fault(0x1000)
    assert d.step(RESET).state == S.FAULT  # level, no edge
    assert d.step(0).state == S.FAULT
    assert d.step(RESET).state == S.SWITCH_ON_DISABLED


def test_stale_rpdo_stamp_does_not_fault_again_after_reset():
    d = Driver()
    d.enable()
    d.step(ENABLE, rpdo=False, dt=0.004)
    assert d.drive.state == S.FAULT
    out = d.step(RESET, rpdo=False)
    assert out.state == S.SWITCH_ON_DISABLED
    assert d.step(0, rpdo=False).state == S.SWITCH_ON_DISABLED  # same stale stamp: no new fault
    d.step(SHUTDOWN)  # a fresh RPDO restarts the monitoring
    assert d.step(SHUTDOWN, rpdo=False, dt=0.004).state == S.FAULT


def test_no_rpdo_monitoring_before_the_first_rpdo():
    d = Driver()
    for _ in range(10):
        assert d.step(0, rpdo=False).state == S.SWITCH_ON_DISABLED


def test_raise_fault_other_code_and_register():
    d = Driver()
    d.enable()
    d.drive.raise_fault(0x2310, info=7)  # continuous over-current
    out = d.step(ENABLE, 500)
    assert out.state == S.FAULT and out.torque == 0
    assert out.error_code == 0x2310
    assert out.error_register == drive_profile.ERR_REG_GENERIC | drive_profile.ERR_REG_CURRENT
    assert out.emcy[0].data[:3] == bytes((S.OPERATION_ENABLED, 7, 0))


def test_fault_reaction_brakes_before_fault():
    d = Driver(CiA402Drive(DriveParameters(fault_reaction_option=2)))
    d.enable()
    d.drive.raise_fault(0x1000)
    out = d.step(ENABLE, 500, velocity=fast(-1.0))
    assert out.state == S.FAULT_REACTION_ACTIVE
    assert shows(out.statusword, S.FAULT_REACTION_ACTIVE)
    assert out.torque > 0  # braking a negative velocity
    out = d.step(ENABLE, 500, velocity=0)
    assert out.state == S.FAULT and out.torque == 0  # 14


def test_heartbeat_consumer_timeout_faults_per_abort_connection_option():
    d = Driver(CiA402Drive(DriveParameters(heartbeat_consumer_s=0.25)))
    d.enable()
    out = d.step(ENABLE, 100, heartbeat_t=0.0, dt=0.25 - d.t)
    assert out.state == S.OPERATION_ENABLED
    out = d.step(ENABLE, 100, heartbeat_t=0.0, dt=0.002)
    assert out.state == S.FAULT
    assert out.emcy[0].code == drive_profile.EMCY_HEARTBEAT


@pytest.mark.parametrize(
    ("option", "state"),
    [
        (0, S.OPERATION_ENABLED),
        (2, S.SWITCH_ON_DISABLED),
        (3, S.QUICK_STOP_ACTIVE),
    ],
)
def test_abort_connection_options(option, state):
    d = Driver(
        CiA402Drive(DriveParameters(heartbeat_consumer_s=0.1, abort_connection_option=option))
    )
    d.enable()
    out = d.step(ENABLE, 100, heartbeat_t=0.0, velocity=fast(1.0), dt=0.2)
    assert out.state == state
    assert not out.emcy


def test_reset_returns_to_power_on():
    d = Driver()
    d.enable()
    d.drive.raise_fault(0x1000)
    d.step(ENABLE)
    d.drive.reset()
    assert d.drive.state == S.NOT_READY_TO_SWITCH_ON
    assert d.drive.error_history == []
    assert d.step(0).state == S.SWITCH_ON_DISABLED


@pytest.mark.parametrize(
    "kwargs",
    [
        {"quick_stop_option": 9},
        {"fault_reaction_option": 5},
        {"abort_connection_option": 4},
        {"max_torque_permille": -1},
        {"rated_torque_mnm": 0},
        {"rpdo_timeout_s": float("nan")},
    ],
)
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ValueError):
        CiA402Drive(DriveParameters(**kwargs))


def test_raise_fault_rejects_code_zero():
    with pytest.raises(ValueError):
        CiA402Drive().raise_fault(0)
