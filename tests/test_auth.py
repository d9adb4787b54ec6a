"""The run key and the MAC that tell the rig's own messages from anyone else's."""

from __future__ import annotations

import pytest

from hil.transport.auth import ENV, MAC_BYTES, Signer, key_from_env, new_key
from hil.transport.messages import encode


def test_a_signed_message_verifies_and_any_change_does_not():
    s = Signer(bytes.fromhex(new_key()))
    key = "hil/auv1/controller/command"
    payload = encode("clock", k=3, t=0.3, dt=0.1, stop=False)
    mac = s.sign(key, payload)
    assert len(mac) == MAC_BYTES and s.verify(key, payload, mac)
    assert not s.verify(key, payload, None)  # unsigned
    assert not s.verify(key, payload[:-1] + bytes([payload[-1] ^ 1]), mac)  # tampered
    assert not s.verify("hil/auv1/plant/nav", payload, mac)  # signed for another key
    assert not s.verify(key, payload, mac[:-1])  # cut
    other = Signer(bytes.fromhex(new_key()))  # another run's key
    assert not other.verify(key, payload, mac)


def test_the_key_comes_from_the_environment_only_well_formed():
    k = new_key()
    assert key_from_env({ENV: k}) == bytes.fromhex(k)
    assert key_from_env({}) is None  # a node run alone: no authentication
    with pytest.raises(ValueError, match="hex"):
        key_from_env({ENV: "not hex"})
    with pytest.raises(ValueError, match="16 bytes"):
        key_from_env({ENV: "00ff"})
    assert new_key() != new_key()


def test_the_replay_guard_refuses_a_second_copy_within_its_window_only():
    from hil.transport.auth import ReplayGuard

    g = ReplayGuard(window=3)
    macs = [bytes([i]) * MAC_BYTES for i in range(5)]
    assert [g.replayed(m) for m in macs[:3]] == [False] * 3
    assert g.replayed(macs[1])  # a copy: refused
    assert not g.replayed(macs[3])  # a new one pushes the oldest (0) out of the window
    assert not g.replayed(macs[0])  # ... so 0 is no longer known (the window is bounded)
    assert g.replayed(macs[3]) and g.replayed(macs[0])
