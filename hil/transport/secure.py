"""The secure profile: who may do what on a running rig, enforced by every node.

``hil secure init DIR`` writes, into a directory outside the repository (mode 0700, files
0600):

- ``ca.pem``: the profile's own certificate authority (its private key is not kept: a new
  user means a new profile, ``--force``);
- ``<user>.credentials``: one file per user, a PEM bundle of the user's private key, its
  certificate (common name = the user) and the CA certificate — ``rig`` (the nodes and the
  launcher), the tuning user (default ``tuner``) and read-only users (default ``viewer``);
- ``profile.json``: who is who (no secrets).

A scenario with ``rig.secure = "DIR"`` (or ``--set rig.secure=DIR``) then runs every link of
the rig over mutual TLS (``tls/`` endpoints; each side shows a certificate of the profile's CA,
and each side learns the other's user from it — Zenoh's user/password authentication names
the connecting side to the listener only, so a node could not tell a rig peer it connected to
from anyone), gossip off (no peer can link around a node's rules), and access control that
**denies by default** (:func:`access_control`), by the certificate's common name:

- no certificate of the profile: no link at all;
- ``rig``: anything on ``hil/<vehicle>/**``;
- a read-only user: subscribe only (telemetry, parameter events, liveliness: what ``hil
  status`` needs) — no put, delete, query or token of its own, so it can neither command an
  actuator nor set a parameter nor pose as a node;
- the tuning user: that, and queries on ``hil/<vehicle>/param/<node>`` (one chunk: no ``**``
  or ``hil/<vehicle>/*/…`` selector reaches a service, and the service itself answers a set
  only on its exact key). Zenoh applies a rule only where the rule's key expression *includes*
  the message's, so a wildcard query is not let through by a narrower allow rule.

Clients (``hil param``, ``hil status``) take their credentials file from ``--credentials FILE``
or ``$HIL_ZENOH_CREDENTIALS``, never from the repository. A refused connection is silent in
Zenoh, so the client checks that it has a link and says so.
"""

from __future__ import annotations

import base64
import datetime
import json
import os
import re
from pathlib import Path
from typing import Any

RIG_USER = "rig"


ENV_CREDENTIALS = "HIL_ZENOH_CREDENTIALS"


_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


_PEM = re.compile(rb"-----BEGIN ([A-Z ]+)-----\r?\n.*?-----END \1-----\r?\n?", re.S)


#: how long a profile's certificates are valid
VALID_DAYS = 825


class SecureError(ValueError):
    pass


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise SecureError(f"a user name must be 1-64 of A-Z a-z 0-9 _ . -, got {name!r}")
    return name


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def init_profile(directory: str | Path, tuner: str = "tuner",
                 viewers: tuple[str, ...] = ("viewer",), force: bool = False) -> dict[str, Any]:
    """Create the profile's CA and one credentials file per user; returns the profile."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    d = Path(directory)
    users = [RIG_USER, _check_name(tuner), *(_check_name(v) for v in viewers)]
    if len(set(users)) != len(users):
        raise SecureError(f"user names must differ (and not be {RIG_USER!r}): {users}")
    if (d / "ca.pem").exists() and not force:
        raise SecureError(f"{d}/ca.pem exists: use --force to make a new profile (new "
                          f"credentials for every user)")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=10), now + datetime.timedelta(days=VALID_DAYS)

    def name(cn: str) -> Any:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem(cert: Any) -> bytes:
        return bytes(cert.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name(f"hil secure profile {d.name}"))
          .issuer_name(name(f"hil secure profile {d.name}")).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start)
          .not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, key_cert_sign=True, crl_sign=True,
                                       encipher_only=False, decipher_only=False),
                         critical=True)
          .sign(ca_key, hashes.SHA256()))
    (d / "ca.pem").write_bytes(pem(ca))
    for u in users:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(u)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(u)]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        key_pem = key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
        _write_private(d / f"{u}.credentials", key_pem + pem(cert) + pem(ca))
    profile = {"rig_user": RIG_USER, "tuner": tuner, "read_only": list(viewers),
               "valid_until": end.date().isoformat()}
    (d / "profile.json").write_text(json.dumps(profile, indent=2) + "\n")
    return profile


def load_profile(directory: str | Path) -> dict[str, Any]:
    d = Path(directory)
    try:
        profile = json.loads((d / "profile.json").read_text())
        (d / "ca.pem").read_bytes()
        users = [profile["rig_user"], profile["tuner"], *profile["read_only"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SecureError(f"rig.secure = {str(d)!r} is not a secure profile ({e}); make one "
                          f"with: hil secure init {d}") from None
    profile["users"] = users
    return profile


def read_credentials(path: str | Path) -> tuple[str, bytes, bytes, bytes]:
    """(user, key PEM, certificate PEM, CA PEM) of a credentials file; the user is the
    certificate's common name."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SecureError(f"cannot read credentials from {p}: {e}") from None
    blocks = [(m.group(1), m.group(0)) for m in _PEM.finditer(data)]
    kinds = [k for k, _ in blocks]
    if kinds != [b"PRIVATE KEY", b"CERTIFICATE", b"CERTIFICATE"]:
        raise SecureError(f"{p}: not a credentials file of hil secure init (expected a "
                          f"private key, the user's certificate and the CA's; found "
                          f"{[k.decode() for k in kinds] or 'no PEM block'})")
    cert = blocks[1][1]
    try:
        cn = x509.load_pem_x509_certificate(cert).subject.get_attributes_for_oid(
            NameOID.COMMON_NAME)[0].value
    except (ValueError, IndexError) as e:
        raise SecureError(f"{p}: unreadable certificate ({e})") from None
    return _check_name(str(cn)), blocks[0][1], cert, blocks[2][1]


def _tls(key: bytes, cert: bytes, ca: bytes, listening: bool) -> dict[str, Any]:
    def b64(b: bytes) -> str:
        return base64.b64encode(b).decode()

    tls: dict[str, Any] = {
        "root_ca_certificate_base64": b64(ca),
        "connect_private_key_base64": b64(key),
        "connect_certificate_base64": b64(cert),
        # identity is the certificate of the profile's own CA (its common name, to the access
        # control), not the host name: the same certificates serve every host of a rig
        "verify_name_on_connect": False,
        "enable_mtls": True,  # on the connecting side too, or it shows no certificate
    }
    if listening:
        tls.update({"listen_private_key_base64": b64(key), "listen_certificate_base64": b64(cert)})
    return tls


#: Every Zenoh message kind an access-control rule can name (zenoh 1.x).
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def access_control(vehicle: str, tuner: str, read_only: list[str]) -> dict[str, Any]:
    """The deny-by-default access control every node of a secure rig enforces on its links."""
    here, params = f"hil/{vehicle}/**", f"hil/{vehicle}/param/*"
    rules = [
        {"id": "rig", "permission": "allow", "messages": list(MESSAGES), "key_exprs": [here]},
        # watchers: subscribe to anything of the vehicle, get its samples and tokens
        {"id": "watch-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": [here]},
        {"id": "watch-out", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token"], "key_exprs": [here]},
        # the tuner: queries on a parameter service's key (one chunk), and their replies
        {"id": "tune-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [params]},
        {"id": "tune-out", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_queryable", "reply"], "key_exprs": [f"hil/{vehicle}/param/**"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "rig", "cert_common_names": [RIG_USER]},
                     {"id": "watchers", "cert_common_names": [tuner, *read_only]},
                     {"id": "tuner", "cert_common_names": [tuner]}],
        "policies": [{"rules": ["rig"], "subjects": ["rig"]},
                     {"rules": ["watch-in", "watch-out"], "subjects": ["watchers"]},
                     {"rules": ["tune-in", "tune-out"], "subjects": ["tuner"]}],
    }


def node_overrides(directory: str | Path, vehicle: str, listening: bool = True
                   ) -> dict[str, Any]:
    """Zenoh config overrides of a rig node (or the launcher) in the secure profile."""
    d = Path(directory).resolve()
    profile = load_profile(d)
    user, key, cert, ca = read_credentials(d / f"{RIG_USER}.credentials")
    if user != RIG_USER:
        raise SecureError(f"{d}/{RIG_USER}.credentials is {user!r}'s, not the rig's")
    tuner = profile["tuner"]
    read_only = [u for u in profile["users"] if u not in (RIG_USER, tuner)]
    return {
        "transport/link/tls": _tls(key, cert, ca, listening),
        "scouting/gossip/enabled": False,
        "access_control": access_control(vehicle, tuner, read_only),
    }


def client_overrides(credentials: str | Path | None = None) -> dict[str, Any]:
    """Zenoh overrides of a client: its credentials file from the argument, else
    ``$HIL_ZENOH_CREDENTIALS``; none if neither is given (then a secure rig refuses the
    connection)."""
    path = credentials or os.environ.get(ENV_CREDENTIALS)
    if not path:
        return {}
    _, key, cert, ca = read_credentials(path)
    return {"transport/link/tls": _tls(key, cert, ca, listening=False),
            "scouting/gossip/enabled": False}
