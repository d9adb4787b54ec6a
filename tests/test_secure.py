"""The secure profile's access control, on a real enforcing Zenoh peer: who may do what.

One session stands in for a rig node (listening on mutual TLS with the profile's node
overrides: gossip off, deny-by-default access control by certificate); the others connect as
the profile's users, as ``hil param`` / ``hil status`` / a hostile lab neighbour would. A
denied message is silent in Zenoh, so each refusal is shown against an allowed marker sent
after it on the same key: once the marker has arrived, the refused message would have too.
"""

from __future__ import annotations

import threading

import pytest

from hil.testing import reserve_ports, wait_for
from hil.transport.secure import client_overrides, init_profile, node_overrides
from hil.transport.session import open_session

V = "auv1"
INPUTS = ("controller/command", "plant/nav", "driver/feedback")  # what moves the vehicle
WILD = (f"hil/{V}/**", f"hil/{V}/*/controller", "hil/*/param/controller",
        f"hil/{V}/param/**", f"hil/{V}/param/controller/**")


class Node:
    """The enforcing side: a node's inputs, its parameter service and its liveliness token."""

    def __init__(self, sec, port):
        self.s = open_session([f"tls/127.0.0.1:{port}"], [], overrides=node_overrides(sec, V))
        self.lock = threading.Lock()
        self.got: dict[str, list[bytes]] = {k: [] for k in INPUTS}
        self.queries: list[str] = []
        self.tokens: list[str] = []
        for k in INPUTS:
            self.s.declare_subscriber(f"hil/{V}/{k}", self._on(k))
        self.s.declare_queryable(f"hil/{V}/param/controller/**", self._on_query)
        self.s.liveliness().declare_subscriber(f"hil/{V}/alive/*", self._on_token)
        self.token = self.s.liveliness().declare_token(f"hil/{V}/alive/controller")
        self.truth = self.s.declare_publisher(f"hil/{V}/plant/truth")

    def _on(self, k):
        def cb(sample):
            with self.lock:
                self.got[k].append(sample.payload.to_bytes())
        return cb

    def _on_query(self, query):
        with self.lock:
            self.queries.append(str(query.key_expr))
        query.reply(f"hil/{V}/param/controller", b"answer")

    def _on_token(self, sample):
        with self.lock:
            self.tokens.append(str(sample.key_expr))

    def close(self):
        self.token.undeclare()
        self.s.close()


@pytest.fixture
def secure_node(tmp_path):
    sec = tmp_path / "secrets"
    init_profile(sec, viewers=("viewer", "viewer2"))
    port = reserve_ports(1)
    node = Node(sec, port)
    sessions = []

    def connect(user, credentials=None):
        """A client session as ``user`` (None: no certificate), with its credentials file
        (default: the profile's); waits for its link unless it is expected to be refused."""
        cred = credentials or (sec / f"{user}.credentials" if user else None)
        over = client_overrides(cred) if cred else {}
        s = open_session([], [f"tls/127.0.0.1:{port}"], overrides=over)
        sessions.append(s)
        if user and credentials is None:
            wait_for(lambda: list(s.info.peers_zid()), 30.0, f"{user}'s link to the node")
        return s

    yield node, connect
    for s in sessions:
        s.close()
    node.close()


def _answers(session, key):
    return [r.ok.payload.to_bytes() for r in session.get(f"{key}?op=set", timeout=2.0)
            if r.ok is not None]


def _marker(node, rig, key, n):
    """The rig user's put after the refused ones: wait until it is in."""
    rig.put(f"hil/{V}/{key}", f"marker{n}".encode())
    wait_for(lambda: f"marker{n}".encode() in node.got[key], 30.0, f"the rig's marker on {key}")


def test_a_viewer_watches_and_can_do_nothing_else(secure_node):
    node, connect = secure_node
    rig, viewer = connect("rig"), connect("viewer")
    truth = []
    viewer.declare_subscriber(f"hil/{V}/plant/truth", lambda s: truth.append(1))
    wait_for(lambda: node.truth.put(b"x") or truth, 30.0, "telemetry at the viewer")
    alive = [str(r.ok.key_expr) for r in viewer.liveliness().get(f"hil/{V}/alive/*", timeout=5.0)
             if r.ok is not None]
    assert alive == [f"hil/{V}/alive/controller"]  # hil status sees who is up
    for n, key in enumerate(INPUTS):
        viewer.put(f"hil/{V}/{key}", b"forged")
        viewer.delete(f"hil/{V}/{key}")
        _marker(node, rig, key, n)
    fake = viewer.liveliness().declare_token(f"hil/{V}/alive/driver")  # pose as a node
    real = rig.liveliness().declare_token(f"hil/{V}/alive/plant")
    wait_for(lambda: f"hil/{V}/alive/plant" in node.tokens, 30.0, "the rig's token")
    for key in (f"hil/{V}/param/controller", f"hil/{V}/param/*", *WILD):
        assert _answers(viewer, key) == [], key  # no set, no get, by any selector
    assert _answers(rig, f"hil/{V}/param/controller") == [b"answer"]  # after the viewer's
    with node.lock:
        assert all(m.startswith(b"marker") for k in INPUTS for m in node.got[k]), node.got
        assert node.queries == [f"hil/{V}/param/controller"]  # only the rig's reached it
        assert f"hil/{V}/alive/driver" not in node.tokens
    fake.undeclare()
    real.undeclare()


def test_the_tuner_queries_a_service_by_its_key_only_and_commands_nothing(secure_node):
    node, connect = secure_node
    rig, tuner = connect("rig"), connect("tuner")
    assert _answers(tuner, f"hil/{V}/param/controller") == [b"answer"]
    assert _answers(tuner, f"hil/{V}/param/*") == [b"answer"]  # hil param get (all nodes)
    for key in WILD:
        assert _answers(tuner, key) == [], key
    tuner.put(f"hil/{V}/controller/command", b"forged")
    _marker(node, rig, "controller/command", 0)
    with node.lock:
        assert node.queries == [f"hil/{V}/param/controller", f"hil/{V}/param/*"]
        assert node.got["controller/command"] == [b"marker0"]


def test_only_holders_of_the_profiles_certificates_link_and_a_second_viewer_only_watches(
        secure_node, tmp_path):
    node, connect = secure_node
    init_profile(tmp_path / "other")  # another profile: its own CA, its own "rig"
    rig, viewer2 = connect("rig"), connect("viewer2")
    anon = connect(None)  # no certificate at all
    alien = connect("rig", tmp_path / "other" / "rig.credentials")
    for s, who in ((anon, b"anonymous"), (alien, b"alien"), (viewer2, b"viewer2")):
        s.put(f"hil/{V}/controller/command", who)
    assert _answers(viewer2, f"hil/{V}/param/controller") == []
    assert _answers(alien, f"hil/{V}/param/controller") == []
    _marker(node, rig, "controller/command", 0)
    assert list(anon.info.peers_zid()) == [] and list(alien.info.peers_zid()) == []
    with node.lock:
        assert node.got["controller/command"] == [b"marker0"] and node.queries == []
    over = node_overrides(tmp_path / "secrets", V)
    assert over["access_control"]["default_permission"] == "deny"
    assert over["scouting/gossip/enabled"] is False


def test_profile_files_are_private_and_bad_credentials_are_a_clear_error(tmp_path):
    from hil.transport.secure import SecureError, read_credentials

    sec = tmp_path / "s"
    prof = init_profile(sec, tuner="alice", viewers=("bob", "carol"))
    assert oct(sec.stat().st_mode & 0o777) == "0o700"
    for u in ("rig", "alice", "bob", "carol"):
        f = sec / f"{u}.credentials"
        assert oct(f.stat().st_mode & 0o777) == "0o600"
        assert read_credentials(f)[0] == u  # the user is the certificate's common name
    assert prof["tuner"] == "alice" and prof["read_only"] == ["bob", "carol"]
    acl = node_overrides(sec, V)["access_control"]
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert names == {"rig": ["rig"], "watchers": ["alice", "bob", "carol"], "tuner": ["alice"]}
    with pytest.raises(SecureError, match="exists: use --force"):
        init_profile(sec)
    (tmp_path / "junk").write_text("rig:password\n")  # the old user:password form
    with pytest.raises(SecureError, match="not a credentials file"):
        read_credentials(tmp_path / "junk")
    with pytest.raises(SecureError, match="cannot read"):
        client_overrides(tmp_path / "missing")
    with pytest.raises(SecureError, match="not a secure profile"):
        node_overrides(tmp_path, V)
    with pytest.raises(SecureError, match="must differ"):
        init_profile(tmp_path / "t", tuner="rig")
