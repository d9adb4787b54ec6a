"""The secure profile: only the tuning user may read or set parameters.

``hil secure init DIR`` writes, into a directory outside the repository (mode 0700, files
0600):

- ``users.txt``: the Zenoh user/password dictionary the nodes check connectors against;
- ``<user>.credentials``: one ``user:password`` line per user — ``rig`` (the nodes and the
  launcher), the tuning user (default ``tuner``) and read-only users (default ``viewer``);
- ``profile.json``: who is who (no passwords).

A scenario with ``rig.secure = "DIR"`` (or ``--set rig.secure=DIR``) then runs every node with:
user/password authentication on its listening endpoint (``transport/auth/usrpwd`` with the
dictionary), gossip off (no peer can link around a node's rules), and access control denying
``put``, ``delete`` and ``query`` on ``hil/<vehicle>/param/**`` (ingress) to every user but the
tuning one. Telemetry is untouched, so a read-only user still sees every topic.

Clients (``hil param``, ``hil status``) take their credentials from ``--credentials FILE`` or
the environment (``HIL_ZENOH_USER``, ``HIL_ZENOH_PASSWORD``), never from the repository. A
refused connection is silent in Zenoh, so the client checks that it has a link and says so.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from pathlib import Path
from typing import Any

RIG_USER = "rig"


ENV_USER = "HIL_ZENOH_USER"


ENV_PASSWORD = "HIL_ZENOH_PASSWORD"


_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class SecureError(ValueError):
    pass


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise SecureError(f"a user name must be 1-64 of A-Z a-z 0-9 _ . -, got {name!r}")
    return name


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def init_profile(directory: str | Path, tuner: str = "tuner",
                 viewers: tuple[str, ...] = ("viewer",), force: bool = False) -> dict[str, Any]:
    """Create the profile's secrets; returns the profile (no passwords)."""
    d = Path(directory)
    users = [RIG_USER, _check_name(tuner), *(_check_name(v) for v in viewers)]
    if len(set(users)) != len(users):
        raise SecureError(f"user names must differ (and not be {RIG_USER!r}): {users}")
    if (d / "users.txt").exists() and not force:
        raise SecureError(f"{d}/users.txt exists: use --force to make new passwords")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    pw = {u: secrets.token_urlsafe(18) for u in users}
    _write_private(d / "users.txt", "".join(f"{u}:{pw[u]}\n" for u in users))
    for u in users:
        _write_private(d / f"{u}.credentials", f"{u}:{pw[u]}\n")
    profile = {"rig_user": RIG_USER, "tuner": tuner, "read_only": list(viewers)}
    (d / "profile.json").write_text(json.dumps(profile, indent=2) + "\n")
    return profile


def load_profile(directory: str | Path) -> dict[str, Any]:
    d = Path(directory)
    try:
        profile = json.loads((d / "profile.json").read_text())
        users = [line.split(":", 1)[0] for line in (d / "users.txt").read_text().splitlines()
                 if ":" in line]
    except (OSError, ValueError) as e:
        raise SecureError(f"rig.secure = {str(d)!r} is not a secure profile ({e}); make one "
                          f"with: hil secure init {d}") from None
    profile["users"] = users
    return profile


def _read_credentials(path: str | Path) -> tuple[str, str]:
    p = Path(path)
    try:
        line = p.read_text().strip().splitlines()[0]
    except (OSError, IndexError) as e:
        raise SecureError(f"cannot read credentials from {p}: {e}") from None
    if ":" not in line:
        raise SecureError(f"{p}: expected one line user:password")
    user, password = line.split(":", 1)
    return _check_name(user), password


def node_overrides(directory: str | Path, vehicle: str, listening: bool = True
                   ) -> dict[str, Any]:
    """Zenoh config overrides of a rig node (or the launcher) in the secure profile."""
    d = Path(directory).resolve()
    profile = load_profile(d)
    user, password = _read_credentials(d / f"{RIG_USER}.credentials")
    others = [u for u in profile["users"] if u != profile["tuner"]]
    auth: dict[str, Any] = {"user": user, "password": password}
    if listening:
        auth["dictionary_file"] = str(d / "users.txt")
    return {
        "transport/auth/usrpwd": auth,
        "scouting/gossip/enabled": False,
        "access_control": {
            "enabled": True,
            "default_permission": "allow",
            "rules": [{"id": "params-tuner-only", "permission": "deny", "flows": ["ingress"],
                       "messages": ["put", "delete", "query"],
                       "key_exprs": [f"hil/{vehicle}/param/**"]}],
            "subjects": [{"id": "not-the-tuner", "usernames": others}],
            "policies": [{"rules": ["params-tuner-only"], "subjects": ["not-the-tuner"]}],
        },
    }


def client_overrides(credentials: str | Path | None = None, user: str | None = None
                     ) -> dict[str, Any]:
    """Zenoh overrides of a client: credentials from a file, else the environment; none if
    neither is given (then a secure rig refuses the connection)."""
    if credentials:
        u, pw = _read_credentials(credentials)
    else:
        pw = os.environ.get(ENV_PASSWORD)
        u = user or os.environ.get(ENV_USER)
        if not pw or not u:
            if user:
                raise SecureError(f"--user {user} needs the password in ${ENV_PASSWORD}")
            return {}
        _check_name(u)
    return {"transport/auth/usrpwd": {"user": u, "password": pw},
            "scouting/gossip/enabled": False}
