"""Chaos in real time: drives and the INS are SIGKILLed and restarted at seeded random
moments of one run. Every restart is survived: a dead drive's torque is off within
three heartbeat periods, the controller holds while data are missing and controls
again once the restarted services are back, and the recording stays readable."""

from __future__ import annotations

import json
import random

import numpy as np
from e2e import start_all

from bus_schemas import drive_profile, keys
from isp_hil.runtime.recording import read_samples

HEARTBEAT_S = drive_profile.PRODUCER_HEARTBEAT_MS / 1000.0
DURATION_S = 24.0


def chaos_plan(seed: int) -> list[tuple[str, float, float]]:
    """(service, kill at s, restart after s): two drives and the INS, in a random
    order, 3.5-4.5 s apart from 5 s on, each back after 1-2 s."""
    rnd = random.Random(seed)
    victims = rnd.sample(["drive1", "drive2", "drive3"], 2) + ["ins"]
    rnd.shuffle(victims)
    plan, t = [], 5.0
    for name in victims:
        plan.append((name, round(t, 2), round(rnd.uniform(1.0, 2.0), 2)))
        t += rnd.uniform(3.5, 4.5)
    return plan


def test_drives_and_the_ins_killed_at_random_are_survived(tmp_path):
    plan = chaos_plan(seed=7)
    faults = tmp_path / "chaos.toml"
    faults.write_text(
        "".join(
            f'[[fault]]\nkind = "kill"\nservice = "{name}"\nstart_s = {at}\n'
            f"restart_after_s = {back}\n"
            for name, at, back in plan
        )
    )
    scenario = tmp_path / "rt100.toml"
    # 100 Hz: at 250 Hz the eight processes keep two cores about 90 % busy, and the
    # restarted ones' start-up (2-3 CPU s each) starves the rest past the drives'
    # 50 ms RPDO watchdog again and again; this test is about surviving restarts.
    scenario.write_text("[controller]\nrate_hz = 100.0\n")
    run_dir, mcap = tmp_path / "run", tmp_path / "chaos.mcap"
    start_all(
        "--clock", "realtime", "--duration", str(DURATION_S), "--scenario", str(scenario),
        "--faults", str(faults), "--record", str(mcap), "--run-dir", str(run_dir),
    )  # fmt: skip
    events = [json.loads(line) for line in (run_dir / "fault_events.jsonl").open()]
    kills = [e for e in events if e["kind"] == "kill"]
    restarts = [e for e in events if e["kind"] == "restart"]
    assert [e["service"] for e in kills] == [name for name, _, _ in plan]
    assert sorted(e["service"] for e in restarts) == sorted(name for name, _, _ in plan)

    plant = np.load(run_dir / "plant_series.npz")
    t, tau = plant["t"], plant["tau"]
    assert t[-1] > DURATION_S - 0.1  # the plant ran to the end
    for kill in kills:
        if not kill["service"].startswith("drive"):
            continue
        node = int(kill["service"][-1])
        back = next(e["t"] for e in restarts if e["service"] == kill["service"])
        off = tau[(t > kill["t"] + 3 * HEARTBEAT_S) & (t < back), node - 1]
        assert off.size and np.all(off == 0), (kill, off[off != 0][:5])
    last_back = max(e["t"] for e in restarts)
    assert np.any(tau[t > last_back + 3.0] != 0)  # controlled again after the last restart
    ctl = (run_dir / "controller.log").read_text()
    assert "drives enabled: control on" in ctl and "stale or missing data" in ctl
    assert json.loads((run_dir / "counters" / "plant.json").read_text())["drives_lost"] == 2

    recorded = [s.key for s in read_samples(mcap)]  # readable to the end
    assert recorded.count(keys.fault_event()) >= 2 * len(plan)
    assert recorded.count(keys.plant_truth()) > 0.9 * DURATION_S * 100
