import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.transport.messages import MESSAGES, MessageError, TopicDecoder, decode, encode
from hil.transport.topics import TOPICS, key, stale_after


def sample_values(name):
    vals = {}
    for f in MESSAGES[name].fields:
        vals[f.name] = {"f": 1.5, "F": 2.0, "i": 3, "b": True, "s": "ok", "m": {"a": 1},
                        "l": [0.1, 0.2, 0.3, 0.4],
                        "v": {"K_y": 0.3, "window": 64, "sign": "forbid", "anti_windup": True,
                              "n_max": None}}[f.kind]
    return vals


@pytest.mark.parametrize("name", list(MESSAGES))
def test_round_trip_every_message(name):
    vals = sample_values(name)
    assert decode(name, encode(name, vals)) == vals


def test_nan_allowed_where_declared_not_in_time():
    v = sample_values("nav")
    v["u"] = math.nan
    assert math.isnan(decode("nav", encode("nav", v))["u"])
    v["t"] = math.nan
    with pytest.raises(MessageError, match="finite"):
        decode("nav", encode("nav", v))


@pytest.mark.parametrize("payload,match", [
    (b"\xc1garbage", "not msgpack"),
    (msgpack.packb({"a": 1}), "not a message"),
    (msgpack.packb(["truth", 1]), "'truth'"),
    (msgpack.packb(["nav", 2] + [0.0] * 15), "version 2"),
    (msgpack.packb(["nav", 1, 0.0]), "fields"),
    (msgpack.packb(["nav", 1, "x"] + [0.0] * 14), "nav.k"),
    (b"\x00" * 70000, "exceeds"),
])
def test_bad_payloads_rejected(payload, match):
    with pytest.raises(MessageError, match=match):
        decode("nav", payload)


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_decoder_never_raises_on_garbage(data):
    d = TopicDecoder()
    assert d("t", "command", data) is None or isinstance(d("t", "command", data), dict)


@pytest.mark.parametrize("bad,match", [({"a": [1]}, "param_event.new"),
                                       ({"a": {"b": 1}}, "param_event.new"),
                                       ({1: 2.0}, "not msgpack")])
def test_value_maps_take_only_scalars(bad, match):
    v = sample_values("param_event")
    v["new"] = bad
    with pytest.raises(MessageError, match=match):
        decode("param_event", msgpack.packb(["param_event", 1] + list(v.values())))


def test_topic_decoder_counts_per_topic():
    d = TopicDecoder()
    assert d("a", "nav", encode("nav", sample_values("nav"))) is not None
    assert d("a", "nav", b"junk") is None and d("b", "nav", b"") is None
    assert d.ok == {"a": 1} and d.errors == {"a": 1, "b": 1}


def test_missing_field_on_encode():
    with pytest.raises(MessageError, match="missing"):
        encode("clock", k=1, t=0.0)


def test_topic_registry():
    assert key("auv1", "controller", "command") == "hil/auv1/controller/command"
    assert stale_after("controller", "command") == pytest.approx(0.3)
    for t in TOPICS:
        assert t.message in MESSAGES
        assert MESSAGES[t.message].json_schema()["required"]
