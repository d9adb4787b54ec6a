"""Back-ends and protocol profiles are chosen by name from one table each, and their base
classes are abstract: an implementation that leaves out a method fails when it is built."""

from __future__ import annotations

import importlib

import pytest

from drivers.protocol import (
    ESC_PROTOCOLS,
    FIN_PROTOCOLS,
    PROTOCOLS,
    DeviceCodec,
    DriverCodec,
    ProtocolConfigError,
    make_profile,
)
from hil.transport.can.bus import BACKENDS, Backend, open_bus
from hil.transport.can.config import INTERFACES, BusConfig


def test_the_rig_sets_up_two_interfaces_itself_and_python_can_the_others():
    # udp_multicast (its group and hop-limit checks, its own send socket) and socketcan (its
    # receive buffer, its availability check); virtual is opened like pcan or slcan
    assert set(BACKENDS) == {"udp_multicast", "socketcan"} < set(INTERFACES)


def test_the_backend_table_opens_the_named_interface():
    with open_bus(BusConfig(interface="virtual", channel="tables", pace=False)) as a, \
            open_bus(BusConfig(interface="virtual", channel="tables", pace=False)) as b:
        a.send(0x123, b"\x01\x02")
        f = b.recv(5.0)
        assert f is not None and (f.arbitration_id, f.data) == (0x123, b"\x01\x02")


def test_a_backend_missing_a_method_fails_at_construction():
    class Deaf(Backend):
        def send(self, arbitration_id, data, is_extended_id):
            pass

        def close(self):
            pass

    with pytest.raises(TypeError, match="recv"):
        Deaf()


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_every_protocol_entry_names_real_codecs(name):
    entry = PROTOCOLS[name]
    mod = importlib.import_module(entry.module)
    assert issubclass(getattr(mod, entry.driver_codec), DriverCodec)
    assert issubclass(getattr(mod, entry.device_codec), DeviceCodec)
    if entry.config is not None:
        assert isinstance(getattr(mod, entry.config), type)


def test_the_protocol_choices_are_the_table():
    assert set(ESC_PROTOCOLS) | set(FIN_PROTOCOLS) == set(PROTOCOLS)
    with pytest.raises(ProtocolConfigError, match="protocol.esc must be one of"):
        make_profile({"esc": "canopen"})


def test_a_codec_missing_a_method_fails_at_construction():
    class Mute(DeviceCodec):
        def claims(self, arbitration_id, is_extended_id):
            return False

    with pytest.raises(TypeError, match="decode"):
        Mute(frozenset({0}))
