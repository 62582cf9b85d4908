"""The run config writes itself (RunConfig.to_toml) and loads back the same.

No Zenoh session opens here: the configs carry explicit loopback endpoints, and
the sessions a run opens from them disable multicast scouting (zenoh_session)."""

from __future__ import annotations

import pytest
from e2e import ROOT

from isp_hil import launcher
from isp_hil.runtime.runconfig import (
    CanSettings,
    MavlinkSettings,
    RunConfig,
    RunSettings,
    ZenohSettings,
    load_run_config,
)
from isp_hil.runtime.scenario import ConfigError
from isp_hil.runtime.transport.shaft import Shaft
from isp_hil.runtime.transport.zenoh_session import service_listen

FAULTS = ROOT / "examples" / "faults" / "tpdo-drop-5pct.toml"


def test_a_config_with_every_setting_changed_loads_back_equal(tmp_path):
    config = RunConfig(
        run=RunSettings(
            clock="realtime",
            duration_s=2.5,
            seed=7,
            controller="ctpid",
            run_dir=str(tmp_path / "run"),
            faults=str(FAULTS),
            record=str(tmp_path / "run.mcap"),
            cycle_deadline_ms=0.5,
            rpdo_timeout_ms=50,
            step_timeout_s=3.0,
            rate_hz=500.0,
            preset="paper",
            drives="rack",
            shaft=str(tmp_path / "shaft"),
        ),
        zenoh=ZenohSettings(
            connect=["tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"],
            mode="peer",
            listen=["tcp/127.0.0.1:0"],
        ),
        can=CanSettings(interface="socketcan", channel="vcan0"),
        mavlink=MavlinkSettings(url="udpin:0.0.0.0:14550", ins_url="udpout:127.0.0.1:14550"),
    )
    path = tmp_path / "run.toml"
    config.save(path)
    assert load_run_config(path) == config


def test_the_default_config_and_its_empty_strings_and_lists_load_back_equal(tmp_path):
    path = tmp_path / "run.toml"
    RunConfig().save(path)
    text = path.read_text()
    assert 'scenario = ""' in text and "listen = []" in text
    assert load_run_config(path) == RunConfig()


def test_the_launchers_config_says_what_its_arguments_say(tmp_path):
    args = launcher.argument_parser().parse_args(
        ["--duration", "3", "--clock", "realtime", "--seed", "4", "--rate", "250"]
        + ["--preset", "paper", "--drives", "rack", "--faults", str(FAULTS), "--sync", "cyclic"]
    )
    args.zenoh_mode, args.rpdo_timeout_ms = "peer", 50  # what main makes of the defaults
    launcher.choose_can_bus(args, None, tmp_path)
    path = tmp_path / "run-local.toml"
    launcher.run_config(args, tmp_path, ["tcp/127.0.0.1:7450"]).save(path)
    config = load_run_config(path)
    assert config == RunConfig(
        run=RunSettings(
            clock="realtime",
            duration_s=3.0,
            seed=4,
            run_dir=str(tmp_path),
            faults=str(FAULTS),
            rpdo_timeout_ms=50,
            rate_hz=250.0,
            preset="paper",
            drives="rack",
        ),
        zenoh=ZenohSettings(
            connect=["tcp/127.0.0.1:7450"], mode="peer", listen=launcher.PEER_LISTEN
        ),
        can=CanSettings(sync="cyclic"),
    )
    text = path.read_text()
    assert 'mode = "peer"' in text and 'sync = "cyclic"' in text and 'drives = "rack"' in text


def test_the_launcher_refuses_a_config_its_services_would_refuse(tmp_path):
    args = launcher.argument_parser().parse_args(["--rate", "0.5"])
    args.zenoh_mode, args.rpdo_timeout_ms = "peer", 0
    launcher.choose_can_bus(args, None, tmp_path)
    with pytest.raises(launcher.LaunchError, match="rate_hz"):
        launcher.run_config(args, tmp_path, ["tcp/127.0.0.1:7450"])


def test_one_hosts_peers_listen_each_on_a_unix_socket_named_after_its_service(tmp_path):
    (endpoint,) = launcher.peer_listen(tmp_path)
    assert endpoint == f"unixsock-stream/{tmp_path}/{{service}}.sock"
    assert service_listen([endpoint], "drive2") == [f"unixsock-stream/{tmp_path}/drive2.sock"]
    assert service_listen(["tcp/127.0.0.1:0"], "drive2") == ["tcp/127.0.0.1:0"]
    # No folder, or one too long for a socket's address: loopback TCP.
    assert launcher.peer_listen(None) == launcher.PEER_LISTEN
    assert launcher.peer_listen(tmp_path / ("x" * 100)) == launcher.PEER_LISTEN


def test_real_time_on_one_host_of_peers_puts_can_on_loopback_datagrams(tmp_path):
    def chosen(*argv, socket_dir=tmp_path / "sockets"):
        args = launcher.argument_parser().parse_args(argv)
        launcher.choose_can_bus(args, socket_dir, tmp_path / "run")
        return args.can_interface, args.can_channel

    sockets, run = tmp_path / "sockets", tmp_path / "run"
    assert chosen("--clock", "realtime") == ("udp_loopback", str(sockets / "can-can0"))
    assert chosen("--clock", "lockstep") == ("zenoh", "can0")
    assert chosen("--clock", "realtime", socket_dir=None) == ("zenoh", "can0")  # hosts, ...
    assert chosen("--clock", "realtime", "--can-interface", "zenoh") == ("zenoh", "can0")
    assert chosen("--can-interface", "socketcan", "--can-channel", "vcan0") == (
        "socketcan",
        "vcan0",
    )
    assert chosen("--can-interface", "udp_loopback", socket_dir=None) == (
        "udp_loopback",
        str(run / "can-can0"),
    )
    assert chosen("--can-interface", "udp_loopback", "--can-channel", "/x/y") == (
        "udp_loopback",
        "/x/y",
    )


def test_a_shaft_is_for_real_time_only(tmp_path):
    config = RunConfig(run=RunSettings(shaft=str(tmp_path / "shaft")))  # lockstep
    with pytest.raises(ConfigError, match="run.shaft needs run.clock realtime"):
        config.validate()
    config.run.clock = "realtime"
    config.validate()


def test_real_time_on_one_host_of_peers_takes_a_shaft_unless_told_not_to(tmp_path):
    def wants(*argv, socket_dir=tmp_path):
        return launcher.wants_shaft(launcher.argument_parser().parse_args(argv), socket_dir)

    assert wants("--clock", "realtime")
    assert not wants("--clock", "realtime", "--no-shaft")
    assert not wants("--clock", "lockstep")  # the torques are the plant's barrier
    assert not wants("--clock", "realtime", socket_dir=None)  # hosts, secured, recorded
    made = launcher.make_shaft()
    try:
        assert made.parent == launcher.SHAFT_DIR and Shaft(made).take_truth() is None
    finally:
        made.unlink()


def test_loopback_datagrams_are_refused_across_hosts_and_in_secured_runs(tmp_path):
    for i, more in enumerate((["--secure"], ["--hosts", str(tmp_path / "hosts.txt")])):
        run_dir = tmp_path / f"run{i}"
        code = launcher.main(["--can-interface", "udp_loopback", "--run-dir", str(run_dir), *more])
        assert code == 1
        said = (run_dir / "start_all.log").read_text()
        assert "udp_loopback is for one host, unsecured" in said
