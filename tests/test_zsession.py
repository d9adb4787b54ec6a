import json

import pytest

from hil.cli import _parser
from hil.cli.common import _rig_overrides
from hil.transport.session import ZenohConfigError, make_config, parse_zenoh_overrides


def get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_builtin_default_is_loopback_peer_without_scouting():
    c = make_config(["tcp/127.0.0.1:7450"], ["tcp/127.0.0.1:7451"])
    assert get(c, "mode") == "peer"
    assert get(c, "scouting/multicast/enabled") is False
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:7450"]
    assert get(c, "connect/endpoints") == ["tcp/127.0.0.1:7451"]
    assert get(c, "transport/link/tx/lease") == 1000
    assert get(c, "connect/retry")["period_init_ms"] == 50  # peers that come up late: soon


def test_a_file_keeps_its_own_connect_retry(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ connect: { retry: { period_init_ms: 2000, period_max_ms: 8000,'
                 ' period_increase_factor: 2 } } }')
    c = make_config([], ["tcp/127.0.0.1:9"], file=f)
    assert get(c, "connect/retry")["period_init_ms"] == 2000


def test_rig_processes_open_without_waiting_clients_wait():
    """The four nodes and the launcher wait for their peers themselves, so their session
    opens at once; a client (hil param, hil status) keeps zenoh's wait for its peers. A
    scenario's zenoh overrides still win."""
    import time

    from hil.scenario.rig import RigConfig
    from hil.testing import free_tcp_base
    from hil.transport.participant import Participant

    rig = RigConfig(zenoh_port=free_tcp_base(4))
    t0 = time.monotonic()
    with Participant("controller", rig):
        t_node = time.monotonic() - t0
    t0 = time.monotonic()
    with Participant("status", rig, listen=False):  # nobody listens: waits the whole scouting delay
        t_client = time.monotonic() - t0
    assert t_client >= 0.4 and t_node < t_client - 0.25
    slow = RigConfig(zenoh_port=free_tcp_base(4),
                     zenoh={"open/return_conditions/connect_scouted": True})
    t0 = time.monotonic()
    with Participant("plant", slow):
        assert time.monotonic() - t0 >= 0.3


def test_file_then_overrides_precedence(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/10.0.0.2:7450"] },'
                 ' scouting: { multicast: { enabled: true } } }')
    c = make_config(["tcp/127.0.0.1:7450"], ["tcp/127.0.0.1:9"], file=f,
                    overrides={"transport/link/tx/lease": 500})
    assert get(c, "connect/endpoints") == ["tcp/10.0.0.2:7450"]  # the file wins over defaults
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:7450"]  # unset in the file: default
    assert get(c, "scouting/multicast/enabled") is False  # never scouts unless overridden
    assert get(c, "transport/link/tx/lease") == 500  # overrides win over everything


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(ZenohConfigError, match="not/a/key"):
        make_config([], [], overrides={"not/a/key": 1})
    with pytest.raises(ZenohConfigError, match="not found"):
        make_config([], [], file=tmp_path / "missing.json5")
    with pytest.raises(ZenohConfigError, match="KEY=VALUE"):
        parse_zenoh_overrides(["novalue"])


def test_cli_zenoh_flags_reach_the_rig_config():
    a = _parser().parse_args(["launch", "--zenoh", "transport/link/tx/lease=500",
                              "--zenoh-config", "/etc/z.json5"])
    over = _rig_overrides(a)
    assert over["rig"]["zenoh"] == {"transport/link/tx/lease": 500}
    assert over["rig"]["zenoh_config"] == "/etc/z.json5"
