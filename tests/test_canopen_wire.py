"""The drive bus on the wire: EDS, DBC, unit conversions, bus load, and the drive
nodes with the master on python-can's in-process virtual bus (real CAN frames)."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace

import can
import canopen
import cantools
import numpy as np
import pytest

from bus_schemas import drive_profile
from bus_schemas.drive_profile import Cia402State as S
from services.controller.canopen_master import CanopenMaster, next_controlword
from services.drive.cia402 import CiA402Drive
from services.drive.node import DriveNode

NODES = drive_profile.DRIVE_NODE_IDS
_channels = itertools.count()


def new_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


@pytest.fixture
def channel():
    return f"isp-test-{next(_channels)}"


@pytest.fixture
def buses(channel):
    opened: list[can.BusABC] = []

    def make() -> can.BusABC:
        bus = new_bus(channel)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


# --- EDS ---------------------------------------------------------------------------------------


def test_eds_loads_and_has_the_profile_objects():
    od = canopen.import_od(str(drive_profile.EDS_PATH), 2)
    assert od[0x1000].default == drive_profile.DEVICE_TYPE == 0x00020192
    assert od[0x1005].default == 0x80
    assert od[0x1006].default == drive_profile.SYNC_PERIOD_US
    assert od[0x1014].default == 0x82  # $NODEID + 0x80
    assert od[0x1017].default == drive_profile.PRODUCER_HEARTBEAT_MS
    assert drive_profile.split_consumer_heartbeat_entry(od[0x1016][1].default) == (
        drive_profile.MASTER_NODE_ID,
        drive_profile.CONSUMER_HEARTBEAT_MS,
    )
    assert od[0x1400][5].default == drive_profile.RPDO_TIMEOUT_MS
    assert od[0x1018][4].default == 0x20250002  # serial number per node
    assert od[0x6060].default == drive_profile.MODE_CST
    assert od[0x6060].data_type == canopen.objectdictionary.INTEGER8
    assert od[0x6072].default == drive_profile.MAX_TORQUE_PERMILLE
    assert od[0x6076].default == drive_profile.RATED_TORQUE_MNM
    assert od[0x6076].data_type == canopen.objectdictionary.UNSIGNED32
    assert od[0x608F][1].default == drive_profile.COUNTS_PER_REV and od[0x608F][2].default == 1
    assert od[0x6502].default & drive_profile.SUPPORTED_DRIVE_MODES
    for index in (
        0x1001,
        0x603F,
        0x6007,
        0x605A,
        0x605E,
        0x6040,
        0x6041,
        0x6061,
        0x6064,
        0x606C,
        0x6071,
        0x6077,
        0x1008,
        0x1003,
    ):
        assert index in od
    assert math.isclose(
        drive_profile.MAX_TORQUE_PERMILLE * drive_profile.RATED_TORQUE_MNM / 1e6, 12.2
    )


def _maps(node) -> dict[str, object]:
    return {
        **{f"T{k}": m for k, m in node.tpdo.map.items()},
        **{f"R{k}": m for k, m in node.rpdo.map.items()},
    }


@pytest.mark.parametrize("role", ["local", "remote"])
def test_pdo_mappings_as_specified(role, buses):
    network = canopen.Network(buses())
    node = (canopen.LocalNode if role == "local" else canopen.RemoteNode)(
        3, str(drive_profile.EDS_PATH)
    )
    network.add_node(node)
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    maps = _maps(node)
    layout = {
        name: (m.cob_id, m.trans_type, [(v.index, v.subindex, v.length) for v in m.map])
        for name, m in maps.items()
        if m.enabled
    }
    assert layout == {
        "R1": (0x203, 255, [(0x6040, 0, 16), (0x6071, 0, 16)]),
        "T1": (0x183, 1, [(0x6041, 0, 16), (0x6064, 0, 32)]),
        "T2": (0x283, 1, [(0x606C, 0, 32), (0x6077, 0, 16)]),
    }
    assert maps["R1"].length // 8 == drive_profile.RPDO1_DLC
    assert maps["T1"].length // 8 == drive_profile.TPDO1_DLC
    assert maps["T2"].length // 8 == drive_profile.TPDO2_DLC


# --- DBC ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dbc():
    return cantools.database.load_file(str(drive_profile.DBC_PATH))


def test_dbc_frames_for_nodes_1_to_3(dbc):
    ids = {m.frame_id: m.length for m in dbc.messages}
    assert ids[0x000] == 2 and ids[0x080] == 0 and ids[0x77F] == 1
    for n in NODES:
        assert ids[drive_profile.emcy_id(n)] == 8
        assert ids[drive_profile.tpdo_id(n, 1)] == drive_profile.TPDO1_DLC
        assert ids[drive_profile.rpdo_id(n, 1)] == drive_profile.RPDO1_DLC
        assert ids[drive_profile.tpdo_id(n, 2)] == drive_profile.TPDO2_DLC
        assert ids[drive_profile.sdo_tx_id(n)] == ids[drive_profile.sdo_rx_id(n)] == 8
        assert ids[drive_profile.heartbeat_id(n)] == 1


def test_dbc_scaling_matches_the_conversions(dbc):
    rpdo = dbc.get_message_by_frame_id(0x201)
    tpdo1 = dbc.get_message_by_frame_id(0x181)
    tpdo2 = dbc.get_message_by_frame_id(0x281)
    assert rpdo.get_signal_by_name("TargetTorque").scale == pytest.approx(
        drive_profile.TORQUE_FACTOR_NM
    )
    assert math.isclose(drive_profile.TORQUE_FACTOR_NM, 0.0061)
    assert tpdo1.get_signal_by_name("PositionActual").scale == pytest.approx(
        2 * math.pi / 4194304, rel=1e-15
    )
    assert tpdo2.get_signal_by_name("VelocityActual").scale == pytest.approx(
        drive_profile.VELOCITY_FACTOR_RAD_S, rel=1e-15
    )
    assert tpdo2.get_signal_by_name("TorqueActual").scale == pytest.approx(0.0061)


def test_dbc_decodes_tpdos_made_by_canopen(dbc, buses):
    network = canopen.Network(buses())
    node = canopen.LocalNode(2, str(drive_profile.EDS_PATH))
    network.add_node(node)
    node.tpdo.read(from_od=True)
    position = drive_profile.rad_to_counts(-1.234)
    velocity = drive_profile.rad_s_to_counts_s(0.5)
    torque = drive_profile.torque_nm_to_permille(-3.3)
    node.tpdo[1][0x6041].raw = 0x1637
    node.tpdo[1][0x6064].raw = position
    node.tpdo[2][0x606C].raw = velocity
    node.tpdo[2][0x6077].raw = torque
    t1 = dbc.decode_message(node.tpdo[1].cob_id, bytes(node.tpdo[1].data))
    t2 = dbc.decode_message(node.tpdo[2].cob_id, bytes(node.tpdo[2].data))
    assert t1["Statusword"] == 0x1637
    assert t1["PositionActual"] == pytest.approx(drive_profile.counts_to_rad(position), abs=1e-12)
    assert t1["PositionActual"] == pytest.approx(-1.234, abs=drive_profile.POSITION_FACTOR_RAD)
    assert t2["VelocityActual"] == pytest.approx(
        drive_profile.counts_s_to_rad_s(velocity), abs=1e-12
    )
    assert t2["TorqueActual"] == pytest.approx(
        drive_profile.permille_to_torque_nm(torque), abs=1e-12
    )


def test_dbc_and_canopen_agree_on_rpdo1_both_ways(dbc, buses):
    network = canopen.Network(buses())
    remote = canopen.RemoteNode(1, str(drive_profile.EDS_PATH))
    network.add_node(remote)
    remote.rpdo.read(from_od=True)
    pdo = remote.rpdo[1]
    pdo[0x6040].raw = drive_profile.CMD_ENABLE_OPERATION
    pdo[0x6071].raw = drive_profile.torque_nm_to_permille(-7.5)
    decoded = dbc.decode_message(0x201, bytes(pdo.data))
    assert decoded["Controlword"] == 0x0F
    assert decoded["TargetTorque"] == pytest.approx(-1230 * 0.0061)
    # cantools -> canopen
    data = dbc.encode_message(0x201, {"Controlword": 0x06, "TargetTorque": 12.2})
    pdo.on_message(0x201, bytearray(data), 0.0)
    assert pdo[0x6040].raw == 0x06
    assert pdo[0x6071].raw == 2000


# --- unit conversions --------------------------------------------------------------------------


def test_torque_conversion_rounds_half_to_even_and_saturates():
    assert drive_profile.torque_nm_to_permille(12.2) == 2000
    assert drive_profile.torque_nm_to_permille(1.0) == 164  # 163.93
    assert drive_profile.torque_nm_to_permille(-1.0) == -164
    # Ties go to even, as numpy.rint does in the embedded run (exact ties need exact
    # floats: 1 N m rated torque makes 1 unit = 1 mN m).
    assert [
        drive_profile.torque_nm_to_permille(x, rated_torque_nm=1.0)
        for x in (0.0005, 0.0015, 0.0025, -0.0025)
    ] == [0, 2, 2, -2]
    assert [drive_profile.round_saturate(x, -9, 9) for x in (0.5, 1.5, -0.5, 8.7, 9.5, -12.0)] == [
        0,
        2,
        0,
        9,
        9,
        -9,
    ]
    assert drive_profile.torque_nm_to_permille(200.0) == 32767  # INTEGER16 limits
    assert drive_profile.torque_nm_to_permille(-200.0) == -32768
    assert drive_profile.torque_nm_to_permille(math.inf) == 32767
    assert drive_profile.torque_nm_to_permille(-math.inf) == -32768
    with pytest.raises(ValueError):
        drive_profile.torque_nm_to_permille(math.nan)
    assert drive_profile.torque_nm_to_permille(0.5 * 0.0061) == 0  # 0.5 after tau / rated * 1000
    assert drive_profile.permille_to_torque_nm(2000) == pytest.approx(12.2)
    assert drive_profile.permille_to_torque_nm(-32768) == pytest.approx(-199.8848)
    assert drive_profile.torque_nm_to_permille(1.0, rated_torque_nm=2.0) == 500


def test_torque_conversion_agrees_with_numpy_rint():
    rng = np.random.default_rng(1)
    taus = np.concatenate([rng.uniform(-15, 15, 2000), (np.arange(-40, 40) + 0.5) * 0.0061])
    expected = np.clip(np.rint(taus / drive_profile.RATED_TORQUE_NM * 1000.0), -32768, 32767)
    assert [drive_profile.torque_nm_to_permille(float(x)) for x in taus] == expected.astype(
        int
    ).tolist()


def test_position_and_velocity_conversions():
    assert drive_profile.rad_to_counts(2 * math.pi) == 4194304
    assert drive_profile.rad_to_counts(-math.pi / 2) == -(2**20)
    assert drive_profile.counts_to_rad(2**21) == pytest.approx(math.pi)
    for counts in (-123456, -1, 0, 1, 7, 262143):
        assert drive_profile.rad_to_counts(drive_profile.counts_to_rad(counts)) == counts
        assert drive_profile.rad_s_to_counts_s(drive_profile.counts_s_to_rad_s(counts)) == counts
    assert drive_profile.rad_to_counts(1e9) == drive_profile.INT32_MAX
    assert drive_profile.rad_to_counts(-1e9) == drive_profile.INT32_MIN
    assert drive_profile.rad_s_to_counts_s(1e9) == drive_profile.INT32_MAX
    with pytest.raises(ValueError):
        drive_profile.rad_s_to_counts_s(math.nan)


def test_cob_ids_and_their_description():
    assert [
        drive_profile.tpdo_id(2, 1),
        drive_profile.rpdo_id(2, 1),
        drive_profile.tpdo_id(2, 2),
    ] == [0x182, 0x202, 0x282]
    assert (
        drive_profile.emcy_id(3),
        drive_profile.sdo_tx_id(3),
        drive_profile.sdo_rx_id(3),
        drive_profile.heartbeat_id(3),
    ) == (
        0x83,
        0x583,
        0x603,
        0x703,
    )
    assert drive_profile.describe_cob_id(0x000) == ("NMT", 0)
    assert drive_profile.describe_cob_id(0x080) == ("SYNC", 0)
    assert drive_profile.describe_cob_id(0x083) == ("EMCY", 3)
    assert drive_profile.describe_cob_id(0x281) == ("TPDO2", 1)
    assert drive_profile.describe_cob_id(0x77F) == ("HEARTBEAT", 0x7F)
    assert drive_profile.describe_cob_id(0x123) is None
    assert drive_profile.describe_cob_id(0x180) is None
    with pytest.raises(ValueError):
        drive_profile.tpdo_id(0)
    with pytest.raises(ValueError):
        drive_profile.heartbeat_id(128)


def test_bus_load_at_1_mbit_1_khz_3_drives():
    assert [drive_profile.frame_bits(n) for n in (0, 4, 6, 8)] == [55, 95, 115, 135]
    assert [drive_profile.frame_bits(n, "none") for n in (0, 4, 6, 8)] == [47, 79, 95, 111]
    dlcs = drive_profile.cycle_dlcs(3)
    assert sorted(dlcs) == [0, 4, 4, 4, 6, 6, 6, 6, 6, 6]
    assert drive_profile.bus_load(dlcs, 1e-3) == pytest.approx(1.030)  # worst-case stuffing
    assert drive_profile.bus_load(dlcs, 1e-3, stuffing="none") == pytest.approx(0.854)
    heartbeats = drive_profile.bus_load([1] * 4, 0.1)  # 3 drives + master at 100 ms
    assert heartbeats == pytest.approx(0.0026)


# --- master state machine driving --------------------------------------------------------------


def test_next_controlword_walks_the_state_machine():
    assert next_controlword(None, "enabled", False, 0) == 0x00
    assert next_controlword(S.SWITCH_ON_DISABLED, "enabled", False, 0) == 0x06
    assert next_controlword(S.READY_TO_SWITCH_ON, "enabled", False, 0x06) == 0x07
    assert next_controlword(S.SWITCHED_ON, "enabled", False, 0x07) == 0x0F
    assert next_controlword(S.OPERATION_ENABLED, "enabled", False, 0x0F) == 0x0F
    assert next_controlword(S.OPERATION_ENABLED, "disabled", False, 0x0F) == 0x06
    assert next_controlword(S.OPERATION_ENABLED, "quick_stop", False, 0x0F) == 0x02
    assert next_controlword(S.FAULT, "enabled", False, 0x0F) == 0x00  # no reset asked
    assert next_controlword(S.FAULT, "enabled", True, 0x00) == 0x80  # rising edge
    assert next_controlword(S.FAULT, "enabled", True, 0x80) == 0x00  # edge again next


# --- the bus: drives and master on the virtual bus, lockstep --------------------------------


class LockstepRig:
    """3 drive nodes + master + a sniffer on one virtual channel, driven in one thread."""

    def __init__(self, make_bus, node_ids=NODES, one_step=False, **master_kwargs):
        #: one_step: a drive takes SYNC through DriveNode.sync, as the drive service
        #: does, not advance_to then handle.
        self.one_step = one_step
        self.sniffer = make_bus()
        self.master_bus = make_bus()
        self.drive_buses = {n: make_bus() for n in node_ids}
        self.torques: dict[int, list[tuple[float, float]]] = {n: [] for n in node_ids}
        self.drives = {
            n: DriveNode(
                self.drive_buses[n],
                n,
                CiA402Drive(),
                on_torque=lambda t, tau, n=n: self.torques[n].append((t, tau)),
            )
            for n in node_ids
        }
        self.master = CanopenMaster(self.master_bus, node_ids, **master_kwargs)
        self.frames: list[tuple[float, int, bytes]] = []
        self.t = 0.0
        self.k = 0

    def pump(self) -> None:
        """Deliver every queued frame, in arrival order per endpoint, until quiet."""
        busy = True
        while busy:
            busy = False
            while (msg := self.sniffer.recv(0)) is not None:
                self.frames.append((self.t, msg.arbitration_id, bytes(msg.data)))
            while (msg := self.master_bus.recv(0)) is not None:
                self.master.handle(msg, self.t)
                busy = True
            for n, bus in self.drive_buses.items():
                while (msg := bus.recv(0)) is not None:
                    if self.one_step and msg.arbitration_id == drive_profile.SYNC_ID:
                        self.drives[n].sync(msg, self.t)
                    else:
                        self.drives[n].handle(msg, self.t)
                    busy = True

    def boot(self) -> None:
        for drive in self.drives.values():
            drive.start(self.t)
        self.pump()

    def cycle(self, torques=None, rpdos: bool = True, feedback=None) -> None:
        """One 1 ms step: drives advance, SYNC, TPDOs, controller output, RPDOs."""
        self.k += 1
        self.t = self.k * 1e-3
        for n, drive in self.drives.items():
            if feedback is not None:
                drive.set_feedback(*feedback(n, self.t))
            if not self.one_step:
                drive.advance_to(self.t)
        self.master.sync(self.t)
        self.pump()
        if torques is not None:
            self.master.set_torques(torques)
        if rpdos:
            self.master.send_rpdos(self.t)
        self.pump()

    def ids(self, since: float = -1.0) -> list[int]:
        return [cob for t, cob, _ in self.frames if t >= since]


def run_to_enabled(rig: LockstepRig, limit: int = 20) -> int:
    rig.master.start_nodes()
    rig.master.enable()
    for i in range(limit):
        rig.cycle()
        if rig.master.all_in(S.OPERATION_ENABLED):
            return i + 1
    raise AssertionError(f"not enabled: {rig.master.states()}")


def test_boot_enable_torque_and_feedback(buses):
    rig = LockstepRig(buses)
    rig.boot()
    assert sorted(rig.ids()) == [0x701, 0x702, 0x703]  # boot-up frames
    assert all(data == b"\x00" for _, _, data in rig.frames)
    for n, st in rig.master.states().items():
        assert st.bootups == 1 and st.nmt_state == drive_profile.NMT_PRE_OPERATIONAL
        assert rig.drives[n].nmt_state == drive_profile.NMT_PRE_OPERATIONAL

    cycles = run_to_enabled(rig)
    assert cycles <= 5
    assert all(d.nmt_state == drive_profile.NMT_OPERATIONAL for d in rig.drives.values())

    def feedback(n, t):
        return drive_profile.rad_to_counts(0.1 * n + t), drive_profile.rad_s_to_counts_s(-0.2 * n)

    torques = {1: 1.0, 2: -2.5, 3: 20.0}
    for _ in range(3):
        rig.cycle(torques, feedback=feedback)
    t = rig.t
    for n, st in rig.master.states().items():
        assert st.state == S.OPERATION_ENABLED
        assert st.statusword & drive_profile.SW_CST_FOLLOWS_COMMAND
        assert st.position_rad == pytest.approx(0.1 * n + t, abs=drive_profile.POSITION_FACTOR_RAD)
        assert st.velocity_rad_s == pytest.approx(-0.2 * n, abs=drive_profile.VELOCITY_FACTOR_RAD_S)
        assert st.last_tpdo1_t == st.last_tpdo2_t == t
        assert st.fresh(t, 1e-3)
    # Torque actual is what the drive applied at this SYNC (the RPDO of the previous cycle).
    assert rig.master.state(1).torque_actual_nm == pytest.approx(164 * 0.0061)
    assert rig.master.state(2).torque_actual_nm == pytest.approx(-410 * 0.0061)
    assert rig.master.state(3).torque_actual_nm == pytest.approx(12.2)  # saturated
    assert rig.master.state(3).statusword & drive_profile.SW_INTERNAL_LIMIT
    # The plant side gets the applied torque on every SYNC.
    assert rig.torques[3][-1] == (t, pytest.approx(12.2))
    assert [tt for tt, _ in rig.torques[1][-3:]] == pytest.approx([t - 2e-3, t - 1e-3, t])
    # One cycle on the wire: SYNC, 6 TPDOs, 3 RPDOs (and no errors anywhere).
    cycle = [cob for tt, cob, _ in rig.frames if tt == t]
    assert sorted(cycle) == sorted(
        [0x80, 0x181, 0x182, 0x183, 0x281, 0x282, 0x283, 0x201, 0x202, 0x203]
    )
    for node in rig.drives.values():
        assert node.counters.bad_dlc == node.counters.unknown_id == node.counters.errors == 0
    assert rig.master.counters.handled == rig.master.counters.received


def test_stopping_rpdos_faults_the_drive_with_emcy_on_the_bus(buses):
    rig = LockstepRig(buses)
    rig.boot()
    run_to_enabled(rig)
    for _ in range(3):
        rig.cycle({1: 2.0, 2: 2.0, 3: 2.0})
    last_rpdo_t = rig.t
    for _ in range(5):  # the controller stops sending RPDOs, SYNC goes on
        rig.cycle(rpdos=False)
    emcys = [(t, cob, data) for t, cob, data in rig.frames if 0x81 <= cob <= 0x83]
    assert sorted(cob for _, cob, _ in emcys) == [0x81, 0x82, 0x83]
    for t, _, data in emcys:
        assert t == pytest.approx(last_rpdo_t + 4e-3)  # > 3 ms after the last RPDO
        assert data[:3] == bytes((0x50, 0x82, 0x11))  # 0x8250, register generic + comm
        assert data[3] == S.OPERATION_ENABLED
    for n, st in rig.master.states().items():
        assert st.state == S.FAULT
        assert st.last_emcy.code == drive_profile.EMCY_RPDO_TIMEOUT
        assert st.torque_actual == 0
        assert rig.drives[n].torque_nm == 0.0
        assert rig.torques[n][-1][1] == 0.0
        assert rig.master.remotes[n].emcy.active[0].code == 0x8250  # canopen's consumer too

    # RPDOs again: the master keeps the drives in Fault until it asks for a reset.
    for _ in range(5):
        rig.cycle({1: 2.0, 2: 2.0, 3: 2.0})
    assert rig.master.all_in(S.FAULT)
    rig.master.fault_reset()
    for _ in range(8):
        rig.cycle({1: 2.0, 2: 2.0, 3: 2.0})
    assert rig.master.all_in(S.OPERATION_ENABLED)
    assert rig.master.state(1).last_emcy.code == drive_profile.EMCY_ERROR_RESET
    assert rig.master.state(1).torque_actual_nm == pytest.approx(328 * 0.0061)


@pytest.fixture
def other_buses():
    opened: list[can.BusABC] = []
    channel = f"isp-test-{next(_channels)}"

    def make() -> can.BusABC:
        opened.append(new_bus(channel))
        return opened[-1]

    yield make
    for bus in opened:
        bus.shutdown()


def through_a_watchdog_fault(rig: LockstepRig, cycles: int, missed: range, after: int) -> None:
    """Boot, enable and ``cycles`` cycles of torque, with no RPDOs in those of ``missed``
    (the drives' RPDO watchdog faults them), then a fault reset and ``after`` cycles."""
    rig.boot()
    run_to_enabled(rig)
    for k in range(cycles):
        rig.cycle({1: 2.0, 2: -1.0, 3: 0.5 * k}, rpdos=k not in missed)
    rig.master.fault_reset()
    for _ in range(after):
        rig.cycle({1: 2.0, 2: -1.0, 3: 0.5})


def test_a_sync_steps_the_drive_once_and_puts_the_same_frames_on_the_bus(buses, other_buses):
    """DriveNode.sync(msg, t) is advance_to(t) then handle(msg, t) with one step of
    the drive model, not two: boot, enable, torque, RPDOs stopped (the watchdog's
    fault), reset, and NMT stop (a STOPPED node, whose SYNC steps nothing) give the
    same frames at the same times, and the same torques."""

    def scenario(rig: LockstepRig) -> int:
        steps = 0
        for drive in rig.drives.values():
            model_step = drive.drive.step

            def counted(*args, _step=model_step):
                nonlocal steps
                steps += 1
                return _step(*args)

            drive.drive.step = counted
        through_a_watchdog_fault(rig, 20, range(5, 10), 10)
        rig.master.send_nmt(drive_profile.NMT_STOP, 3)
        for _ in range(5):
            rig.cycle({1: 2.0, 2: -1.0, 3: 0.5})
        return steps

    two = LockstepRig(buses)
    two_steps = scenario(two)
    one = LockstepRig(other_buses, one_step=True)  # a channel of its own
    one_steps = scenario(one)
    # The same frames at the same times (an EMCY of a step at t comes after the SYNC
    # at t here, before it in the rig's advance_to, which runs before the SYNC).
    assert sorted(one.frames) == sorted(two.frames)
    for n in NODES:  # the torque in effect after each time (two steps may tell it twice)
        assert dict(one.torques[n]) == dict(two.torques[n])
    assert {0x81, 0x82, 0x83} <= set(one.ids())  # the watchdog's EMCYs are in both
    assert one_steps < 0.7 * two_steps  # one step a cycle where it took two (boot, NMT stop: one)


def test_bad_frames_are_rejected_and_counted(buses):
    rig = LockstepRig(buses)
    rig.boot()
    run_to_enabled(rig)
    rig.cycle({1: 1.0, 2: 1.0, 3: 1.0})
    drive = rig.drives[1]
    before = drive.counters_snapshot()
    injector = buses()
    bad = [
        can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10", is_extended_id=False),  # short
        can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False),  # long
        can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),  # unknown id
        can.Message(arbitration_id=0x7F0, data=b"", is_extended_id=False),  # unknown id
        can.Message(arbitration_id=0x201, data=bytes(4), is_extended_id=True),  # 29-bit
        can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x000, data=b"\x81", is_extended_id=False),  # NMT, 1 byte
        can.Message(arbitration_id=0x181, data=b"\x37", is_extended_id=False),  # TPDO, short
        can.Message(arbitration_id=0x081, data=b"\x00\x10", is_extended_id=False),  # EMCY short
        can.Message(arbitration_id=0x701, data=b"", is_extended_id=False),  # heartbeat empty
    ]
    for msg in bad:
        injector.send(msg)
    rig.pump()
    c = drive.counters
    assert c.bad_dlc - before.bad_dlc == 3  # RPDO short, RPDO long, NMT
    assert c.unknown_id - before.unknown_id == 3  # 0x123, 0x7F0, the 29-bit frame
    assert c.ignored - before.ignored == 1  # the remote frame
    assert c.errors == 0
    assert drive.outputs.state == S.OPERATION_ENABLED  # nothing reached the model
    m = rig.master.counters
    assert m.bad_dlc == 3  # TPDO short, EMCY short, heartbeat empty
    assert m.unknown_id == 3 and m.errors == 0
    assert m.received == m.handled + m.foreign + m.unknown_id + m.bad_dlc + m.ignored
    rig.cycle({1: 1.0, 2: 1.0, 3: 1.0})
    assert rig.master.all_in(S.OPERATION_ENABLED)
    # Other nodes' traffic is "foreign", not unknown.
    assert drive.counters.foreign > 0


def test_frames_given_as_pairs_are_handled_as_messages_are(buses, other_buses):
    """``handle_data`` (a Zenoh burst's frames as (COB-ID, data), no message made)
    leaves a master in the state ``handle`` leaves it in, counters included: a twin
    master fed every frame the rig's master gets, good and bad, as pairs."""
    rig = LockstepRig(buses)
    twin = CanopenMaster(other_buses(), NODES)
    handle = rig.master.handle

    def both(msg, t=None):
        if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
            twin.handle_data([(msg.arbitration_id, bytes(msg.data))], t)
        else:  # not a classic 11-bit data frame: never a pair
            twin.handle(msg, t)
        return handle(msg, t)

    rig.master.handle = both
    rig.boot()
    twin.start_nodes(), twin.enable()
    run_to_enabled(rig)
    for _ in range(3):
        rig.cycle({1: 1.0, 2: -2.0, 3: 3.0})
    injector = buses()
    for msg in (
        can.Message(arbitration_id=0x181, data=b"\x37", is_extended_id=False),  # TPDO short
        can.Message(arbitration_id=0x081, data=b"\x00\x10", is_extended_id=False),  # EMCY short
        can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),  # unknown id
        can.Message(arbitration_id=0x181, data=bytes(4), is_extended_id=True),  # 29-bit
    ):
        injector.send(msg)
    rig.cycle({1: 1.0, 2: -2.0, 3: 3.0})
    sent = {"torque_command_nm": 0.0, "controlword": 0, "target_torque": 0}  # the twin sends none
    heard = [{n: replace(st, **sent) for n, st in m.states().items()} for m in (twin, rig.master)]
    assert heard[0] == heard[1]
    counts = [
        {k: v for k, v in m.counters.as_dict().items() if k != "sent"} for m in (twin, rig.master)
    ]
    assert counts[0] == counts[1]
    assert twin.counters.bad_dlc == 2 and twin.counters.unknown_id == 2


def test_drive_frames_given_as_pairs_are_handled_as_messages_are(buses, other_buses):
    """``DriveNode.handle_data`` (a Zenoh burst's frames as (COB-ID, data)) leaves a
    drive where ``handle`` leaves it: twin drives, on a channel of their own, fed
    each frame the rig's drives get, good and bad, as pairs, send the same frames,
    tell the same torques and count the same, through boot, enable, torque, an RPDO
    timeout's fault and its reset, an SDO read and an NMT stop."""
    rig = LockstepRig(buses)
    twin_torques: dict[int, list[tuple[float, float]]] = {n: [] for n in NODES}
    twins = {
        n: DriveNode(
            other_buses(),
            n,
            CiA402Drive(),
            on_torque=lambda t, tau, n=n: twin_torques[n].append((t, tau)),
        )
        for n in NODES
    }
    twin_sniffer = other_buses()
    for n, drive in rig.drives.items():
        twin, handle, advance_to = twins[n], drive.handle, drive.advance_to

        def both(msg, t=None, twin=twin, handle=handle):
            if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                twin.handle_data([(msg.arbitration_id, bytes(msg.data))], t)
            else:  # not a classic 11-bit data frame: never a pair
                twin.handle(msg, t)
            return handle(msg, t)

        def advance_both(t, twin=twin, advance_to=advance_to):
            twin.advance_to(t)
            advance_to(t)

        drive.handle, drive.advance_to = both, advance_both
        twin.start(rig.t)
    through_a_watchdog_fault(rig, 12, range(3, 8), 8)
    injector = buses()
    for msg in (
        can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10", is_extended_id=False),  # short
        can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),  # unknown id
        can.Message(arbitration_id=0x201, data=bytes(4), is_extended_id=True),  # 29-bit
        can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x000, data=b"\x81", is_extended_id=False),  # NMT, 1 byte
        can.Message(
            arbitration_id=0x602, data=b"\x40\x41\x60\x00" + bytes(4), is_extended_id=False
        ),
    ):
        injector.send(msg)
    rig.cycle({1: 2.0, 2: -1.0, 3: 0.5})
    rig.master.send_nmt(drive_profile.NMT_STOP, 3)
    for _ in range(3):
        rig.cycle({1: 2.0, 2: -1.0, 3: 0.5})

    def sent_by_drives(cob_id: int) -> bool:
        what = drive_profile.describe_cob_id(cob_id)
        return what is not None and what[1] in NODES and (cob_id >> 7) in (1, 3, 5, 11, 14)

    twin_frames = []
    while (msg := twin_sniffer.recv(0)) is not None:
        twin_frames.append((msg.arbitration_id, bytes(msg.data)))
    assert twin_frames == [(cob, data) for _, cob, data in rig.frames if sent_by_drives(cob)]
    assert {0x81, 0x82, 0x83, 0x582} <= {cob for cob, _ in twin_frames}  # EMCYs, SDO answer
    for n, drive in rig.drives.items():
        twin = twins[n]
        assert twin_torques[n] == rig.torques[n]
        assert twin.counters == drive.counters
        assert (twin.nmt_state, twin.outputs) == (drive.nmt_state, drive.outputs)
    c = twins[1].counters  # its RPDO short, the NMT short; 0x123, the 29-bit frame
    assert c.bad_dlc == 2 and c.unknown_id == 2 and c.ignored and c.foreign and c.handled


def test_heartbeats_follow_simulated_time(buses):
    rig = LockstepRig(buses)
    rig.boot()
    for _ in range(500):
        rig.cycle(rpdos=False)
    hb = [(t, cob, data) for t, cob, data in rig.frames if cob in (0x701, 0x702, 0x703, 0x77F)]
    drive1 = [t for t, cob, data in hb if cob == 0x701 and data == bytes((0x7F,))]
    assert drive1 == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])  # 0x1017 = 100 ms, pre-op
    master = [t for t, cob, _ in hb if cob == 0x77F]
    assert master == pytest.approx([0.001, 0.101, 0.201, 0.301, 0.401])
    assert rig.master.heartbeat_lost(rig.t, 0.25) == []


def test_master_heartbeat_loss_faults_the_drives(buses):
    rig = LockstepRig(buses)
    rig.boot()
    run_to_enabled(rig)
    for _ in range(50):
        rig.cycle({1: 1.0, 2: 1.0, 3: 1.0})
    assert rig.master.all_in(S.OPERATION_ENABLED)
    last_hb = max(t for t, cob, _ in rig.frames if cob == 0x77F)
    rig.master.heartbeat_period_s = 0.0  # the master's heartbeat stops, PDOs go on
    while rig.t < last_hb + 0.26:
        rig.cycle({1: 1.0, 2: 1.0, 3: 1.0})
    for st in rig.master.states().values():
        assert st.state == S.FAULT
        assert st.last_emcy.code == drive_profile.EMCY_HEARTBEAT
        assert st.last_emcy.t == pytest.approx(last_hb + 0.251)  # > 250 ms consumer time


def test_nmt_reset_node_reboots_the_drive(buses):
    rig = LockstepRig(buses)
    rig.boot()
    run_to_enabled(rig)
    rig.master.send_nmt(drive_profile.NMT_RESET_NODE, 2)
    rig.pump()
    assert rig.drives[2].nmt_state == drive_profile.NMT_PRE_OPERATIONAL
    assert rig.drives[2].outputs.state == S.SWITCH_ON_DISABLED
    st = rig.master.state(2)
    assert st.bootups == 2 and not st.started
    rig.cycle()
    assert rig.master.state(1).state == S.OPERATION_ENABLED
    run_to_enabled(rig)  # NMT start again, back to Operation enabled


def test_nmt_stop_silences_pdos_and_faults_an_enabled_drive(buses):
    rig = LockstepRig(buses)
    rig.boot()
    run_to_enabled(rig)
    rig.master.send_nmt(drive_profile.NMT_STOP, 3)
    rig.pump()
    assert rig.drives[3].nmt_state == drive_profile.NMT_STOPPED
    assert rig.drives[3].outputs.state == S.FAULT  # abort connection option 1
    since = rig.t + 1e-4
    rig.cycle()
    assert 0x183 not in rig.ids(since) and 0x283 not in rig.ids(since)
    assert 0x181 in rig.ids(since)
    assert rig.master.state(3).last_emcy.code == drive_profile.EMCY_COMMUNICATION


def test_tpdo_transmission_type_and_valid_bit_are_honoured(buses):
    rig = LockstepRig(buses)
    rig.boot()
    rig.drives[1].node.sdo[0x1801][2].raw = 10  # TPDO2 every 10th SYNC
    rig.drives[2].node.sdo[0x1801][1].raw = 0x80000282  # TPDO2 not valid
    rig.master.start_nodes()
    rig.pump()
    since = rig.t + 1e-4
    for _ in range(20):
        rig.cycle()
    ids = rig.ids(since)
    assert ids.count(0x281) == 2
    assert ids.count(0x282) == 0
    assert ids.count(0x283) == 20
    assert ids.count(0x181) == ids.count(0x182) == 20


def test_lockstep_run_is_deterministic(buses, channel):
    def run(make_bus):
        rig = LockstepRig(make_bus)
        rig.boot()
        run_to_enabled(rig)
        for k in range(30):
            rig.cycle(
                {1: math.sin(k), 2: -1.0, 3: 0.01 * k},
                feedback=lambda n, t: (int(1e5 * t) * n, 10 * n),
            )
        for _ in range(6):
            rig.cycle(rpdos=False)
        return rig.frames

    first = run(buses)
    second_channel = channel + "-again"
    opened = []

    def make_again():
        bus = new_bus(second_channel)
        opened.append(bus)
        return bus

    try:
        second = run(make_again)
    finally:
        for bus in opened:
            bus.shutdown()
    assert first == second
    assert len(first) > 300


# --- real time: Notifier threads, SDO configuration ----------------------------------------


def test_sdo_configuration_with_notifier_threads(buses):
    t0 = time.monotonic()

    def clock():
        return time.monotonic() - t0

    drives = {n: DriveNode(buses(), n, CiA402Drive(), notifier=True, clock=clock) for n in NODES}
    master = CanopenMaster(buses(), NODES, clock=clock)
    master_bus = master.network.bus
    try:
        for d in drives.values():
            d.start(clock())
        master.configure(producer_heartbeat_ms=50, consumer_heartbeat_ms=500, rpdo_timeout_ms=50)
        for d in drives.values():
            assert d.drive.params.heartbeat_consumer_s == pytest.approx(0.5)
            assert d.drive.params.rpdo_timeout_s == pytest.approx(0.05)
        with master.receiving():
            for n in NODES:
                sdo = master.remotes[n].sdo
                assert sdo[0x1017].raw == 50
                assert sdo[0x6060].raw == drive_profile.MODE_CST
                assert sdo[0x6041].raw == 0x0240  # live value: Switch on disabled
                assert sdo[0x1018][1].raw == 0x49535048
                assert sdo[0x1008].raw == "ISP-HIL CiA402 torque drive"  # segmented
            with pytest.raises(canopen.SdoAbortedError):
                master.remotes[1].sdo[0x6060].raw = 8  # CSP: not supported by this drive
            with pytest.raises(canopen.SdoAbortedError):
                master.remotes[1].sdo[0x605A].raw = 9
        master.start_nodes()
        master.enable()
        master.set_torques([0.5, 0.5, 0.5])
        deadline = time.monotonic() + 5.0
        while not master.all_in(S.OPERATION_ENABLED) and time.monotonic() < deadline:
            now = clock()
            for d in drives.values():
                d.advance_to(now)
            master.sync(now)
            while (msg := master_bus.recv(0.002)) is not None:
                master.handle(msg)
            master.send_rpdos(clock())
        assert master.all_in(S.OPERATION_ENABLED)
        assert all(c > 0 for c in (d.counters.handled for d in drives.values()))
    finally:
        for d in drives.values():
            d.close()
        master.close()


# --- the PDO fast path: struct codecs from the EDS ---------------------------------------------


def test_pdo_codecs_follow_the_eds_mapping_and_the_dbc_agrees(dbc):
    from bus_schemas import pdo

    signals = {
        0x6041: "Statusword",
        0x6064: "PositionActual",
        0x606C: "VelocityActual",
        0x6077: "TorqueActual",
        0x6040: "Controlword",
        0x6071: "TargetTorque",
    }
    od = canopen.import_od(str(drive_profile.EDS_PATH), 1)
    for layout in (pdo.TPDO1, pdo.TPDO2, pdo.RPDO1):
        mapping = od[layout.map_index]
        entries = [pdo.split_mapping(mapping[i].default) for i in range(1, mapping[0].default + 1)]
        assert layout.objects == tuple((i, s) for i, s, _ in entries)
        assert layout.length * 8 == sum(bits for _, _, bits in entries)
        for node in NODES:
            message = dbc.get_message_by_frame_id(layout.cob_id(node))
            assert message.length == layout.length, layout.name
            start = 0
            for (index, _, bits), char in zip(entries, layout.codec.format[1:], strict=True):
                sig = message.get_signal_by_name(signals[index])
                assert (sig.start, sig.length, sig.byte_order) == (start, bits, "little_endian")
                assert sig.is_signed == char.islower(), (layout.name, sig.name)
                start += bits


def test_a_remapped_pdo_gets_a_codec_of_its_own_and_bad_mappings_are_refused():
    from bus_schemas import pdo

    od = canopen.import_od(str(drive_profile.EDS_PATH), 1)
    codec = pdo.codec_of(od, [(0x6077, 0, 16), (0x6041, 0, 16), (0x6064, 0, 32)])
    assert codec.format == "<hHi"
    with pytest.raises(pdo.PdoLayoutError):
        pdo.codec_of(od, [(0x6041, 0, 8)])  # a 16-bit object mapped with 8 bits
