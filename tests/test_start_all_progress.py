"""start_all's progress comes from the services' health: a line each second of the
run, with the plant's simulated time, which no log line carries that often."""

from __future__ import annotations

import io
import json
import re
from itertools import pairwise
from types import SimpleNamespace

import pytest
from e2e import start_all

from bus_schemas import keys, messages
from isp_hil import launcher
from isp_hil.runtime.runconfig import load_run_config

pytestmark = pytest.mark.slow

PROGRESS = re.compile(r"\[start_all\] +(\d+) s: (\w+), t = ([\d.]+) of 3 s, ([\d.]+)x real time")


def test_progress_shows_the_simulated_time_every_second_from_health(tmp_path):
    run_dir = tmp_path / "run"
    _, done = start_all("--duration", "3", "--run-dir", str(run_dir))
    progress = [m for line in done.stderr.splitlines() if (m := PROGRESS.match(line))]
    running = [(int(m[1]), float(m[3])) for m in progress if m[2] == "running"]
    plant_log = [json.loads(line) for line in (run_dir / "plant.log").read_text().splitlines()]
    wall_s = next(e["wall_s"] for e in plant_log if e["msg"] == "finished")
    # In a pipe, a line a second for the run's first seconds (give or take one at the ends).
    dense = int(min(wall_s, launcher.FIRST_SECONDS_S)) - 1
    assert len(running) >= dense, (wall_s, done.stderr)
    elapsed, times = zip(*running, strict=True)
    assert all(b - a <= 2 for a, b in pairwise(elapsed[:dense])), elapsed
    assert list(times) == sorted(times) and 0 <= times[0] < times[-1] <= 3, times
    assert progress[-1][2] == "stopped" and float(progress[-1][3]) == 3.0, progress[-1][0]
    # A pipe's lines are start_all.log's.
    log = (run_dir / "start_all.log").read_text()
    assert all(m[0] in log for m in progress)
    # The config the launcher wrote loads, and says what the arguments did.
    config = load_run_config(run_dir / "run-local.toml")
    assert (config.run.duration_s, config.run.run_dir) == (3.0, str(run_dir))
    assert (config.run.clock, config.zenoh.mode, config.run.drives) == (
        "lockstep",
        "peer",
        "separate",
    )


class FakeSession:
    def declare_subscriber(self, key, handler):
        assert key == keys.health_all()


def sample(name: str, payload: bytes) -> SimpleNamespace:
    """What RunProgress reads of a zenoh sample on a health key."""
    return SimpleNamespace(
        key_expr=keys.health(name), payload=SimpleNamespace(to_bytes=lambda: payload)
    )


def health(name: str, state: str, t: float = 0.0) -> SimpleNamespace:
    return sample(name, messages.encode_health(name, state, int(t * 1000), t, {}))


def test_the_progress_line_says_what_the_health_says():
    progress = launcher.RunProgress(FakeSession(), ["plant", "drive1", "controller"], 3.0)
    assert progress.line() == "starting, not ready: plant, drive1, controller"
    progress._note(health("drive1", "ready"))
    # Anyone may put on a health key of a run that is not secured: no health, ignored.
    progress._note(sample("controller", b"{not json"))
    progress.update()
    assert progress.line() == "starting, not ready: plant, controller"
    for name in ("plant", "controller"):
        progress._note(health(name, "ready"))
    progress._note(health("plant", "running"))
    progress.update()
    assert progress.line() == "running, t = 0.0 of 3 s" and progress.running_since is not None
    progress.running_since -= 2.0  # two seconds later
    progress._note(health("plant", "running", 1.0))
    progress._note(health("controller", "failed"))
    progress.update()
    assert progress.line() == "running, t = 1.0 of 3 s, 0.50x real time, not ready: controller"


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_one_progress_line_rewritten_and_the_log_only_those_kept(tmp_path):
    terminal = Terminal()
    shown = launcher.Launcher(tmp_path, terminal)
    shown.show_progress("1 s: starting", keep=True)
    shown.show_progress("2 s: starting", keep=False)
    shown.say("done")
    shown.show_progress("3 s: stopped", keep=False)
    shown.end_progress()
    assert terminal.getvalue() == (
        "\r[start_all] 1 s: starting\x1b[K\r[start_all] 2 s: starting\x1b[K\n[start_all] done\n"
        "\r[start_all] 3 s: stopped\x1b[K\n"
    )
    log = (tmp_path / "start_all.log").read_text()
    assert log == "[start_all] 1 s: starting\n[start_all] done\n"
