"""Zenoh sessions from one config loader, with a stated precedence:

    built-in default  <  JSON5 file (--zenoh-config)  <  --zenoh KEY=VALUE overrides

Built-in default: peer mode, multicast scouting OFF, explicit ``tcp/127.0.0.1`` listen/connect
endpoints, a 1 s lease (a hung peer is noticed within about a second), and a connect retry
that starts at 50 ms (zenoh's own starts at 1 s: a rig whose processes come up within a
second of each other would wait for it). Real multi-host set-ups give their own endpoints,
mode or routers in the file or the overrides.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable, Mapping

from hil.options import OptionError, parse_assignments

__all__ = ["ZenohConfigError", "make_config", "open_session", "node_endpoints", "LEASE_MS",
           "undeclare_all"]

LEASE_MS = 1000
# a node that comes back (a restart) is linked again within a quarter second
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2}


class ZenohConfigError(ValueError):
    pass


def node_endpoints(base_port: int, nodes: Iterable[str], host: str = "127.0.0.1",
                   scheme: str = "tcp") -> dict[str, str]:
    """Each node listens on its own port: base, base+1, ... in the order given."""
    return {n: f"{scheme}/{host}:{base_port + i}" for i, n in enumerate(nodes)}


def make_config(listen: list[str], connect: list[str], file: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None):
    import zenoh

    if file is not None:
        p = Path(file)
        if not p.is_file():
            raise ZenohConfigError(f"zenoh config file not found: {p}")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except Exception as e:  # zenoh raises its own ZError
            raise ZenohConfigError(f"{p}: {e}") from None
    else:
        cfg = zenoh.Config()
    base: dict[str, Any] = {
        "mode": "peer",
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "transport/link/tx/lease": LEASE_MS,
        "connect/retry": CONNECT_RETRY,
    }
    if file is not None:  # what the file sets wins over the built-in defaults
        pristine = zenoh.Config()
        base = {k: v for k, v in base.items() if _unset(cfg, pristine, k)}
    # never multicast-scout from this rig unless an override says so explicitly
    base["scouting/multicast/enabled"] = False
    for k, v in {**base, **dict(overrides or {})}.items():
        try:
            cfg.insert_json5(k, v if isinstance(v, str) and _is_json5(v) else json.dumps(v))
        except Exception as e:
            raise ZenohConfigError(f"zenoh config {k}={v!r}: {e}") from None
    return cfg


def _unset(cfg: Any, pristine: Any, key: str) -> bool:
    """The file left ``key`` at zenoh's own default (which, for listen endpoints, would be
    every interface: never keep that by accident)."""
    try:
        return cfg.get_json(key) == pristine.get_json(key)
    except Exception:  # a key the file's zenoh version does not know
        return True


def _is_json5(text: str) -> bool:
    try:
        json.loads(text)
        return True
    except ValueError:
        return False


def parse_zenoh_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``--zenoh connect/endpoints='["tcp/10.0.0.2:7447"]'`` -> {key: value} (values:
    hil.options, TOML)."""
    try:
        return dict(parse_assignments(items, "--zenoh"))
    except OptionError as e:
        raise ZenohConfigError(str(e)) from None


def open_session(listen: list[str], connect: list[str], file: str | Path | None = None,
                 overrides: Mapping[str, Any] | None = None):
    import zenoh

    return zenoh.open(make_config(listen, connect, file, overrides))


def connect_only(rig: Any) -> Any:
    """The rig config for a connect-only observer: whatever ``rig.zenoh`` says, never listen
    (the status tool must not take a port a node wants)."""
    return replace(rig, zenoh={**dict(rig.zenoh), "listen/endpoints": []})


def endpoints_text(rig: Any) -> str:
    over = dict(rig.zenoh)
    eps = over.get("connect/endpoints")
    if isinstance(eps, str):
        try:
            eps = json.loads(eps)
        except ValueError:
            eps = [eps]
    if eps is None:
        eps = list(rig.endpoints().values())
    text = " ".join(str(e) for e in eps) if eps else "(no connect endpoints)"
    if rig.zenoh_config:
        text += f" (and zenoh config {rig.zenoh_config})"
    return text


def undeclare_all(subscribers: list[Any]) -> None:
    """Undeclare every subscriber of ``subscribers`` (a closing session's may already be
    gone: never raises) and empty the list."""
    for s in subscribers:
        try:
            s.undeclare()
        except Exception:
            pass
    subscribers.clear()
