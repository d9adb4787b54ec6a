"""Who may speak for a rig node: a per-run key and a MAC on every message.

A Zenoh sample carries no sender identity that a forger could not set, so ``hil launch``
makes a random key for each run and hands it to the nodes it starts in their environment
(``HIL_RUN_KEY``, hex; never on a command line, in a file or in the recording). Every message
a node with the key publishes carries ``HMAC-SHA256(key, key expression | payload)``, cut to
16 bytes, as its Zenoh attachment; on its inputs such a node accepts only messages whose MAC
checks. Anything else — a foreign publisher, a tampered payload, a message for another key —
is counted (``auth.rejected.<topic>``), reported on the node's ``rejected`` topic (so the
recording shows it, with why) and dropped: it never reaches a core. Replays of genuine
messages meet the cores' own checks (the driver's sequence and command-age checks, the
controller's step order).

A node run alone (``hil node`` with no ``HIL_RUN_KEY``) neither signs nor checks, as a node
talking to hand-made peers must; give each process of a hand-assembled rig the same
``HIL_RUN_KEY`` to authenticate it.
"""

from __future__ import annotations

import hmac
import os
import secrets
import threading

__all__ = ["ENV", "MAC_BYTES", "Signer", "ReplayGuard", "REPLAY_WINDOW", "new_key",
           "key_from_env"]

ENV = "HIL_RUN_KEY"
MAC_BYTES = 16  # of HMAC-SHA256: 128 bits, plenty against a forger who cannot see the key
KEY_BYTES = 32


def new_key() -> str:
    """A fresh run key, as the hex text the environment carries."""
    return secrets.token_hex(KEY_BYTES)


def key_from_env(env: dict[str, str] | None = None) -> bytes | None:
    """The run key of this process (None: unauthenticated). A malformed key is an error."""
    text = (os.environ if env is None else env).get(ENV, "")
    if not text:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{ENV} must be hex (a key from hil launch), got {len(text)} chars") \
            from None
    if len(key) < 16:
        raise ValueError(f"{ENV} must hold at least 16 bytes, got {len(key)}")
    return key


class Signer:
    """MACs of one run key over (key expression, payload)."""

    def __init__(self, key: bytes) -> None:
        self._key = bytes(key)

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        # HMAC-SHA256 over key expression, NUL, payload; one-shot (OpenSSL's, every message
        # of the rig is signed and checked: 4.5 us against the incremental object's 6.5)
        return hmac.digest(self._key, key_expr.encode() + b"\x00" + payload,
                           "sha256")[:MAC_BYTES]

    def verify(self, key_expr: str, payload: bytes, mac: bytes | None) -> bool:
        return mac is not None and len(mac) == MAC_BYTES and \
            hmac.compare_digest(self.sign(key_expr, payload), mac)


REPLAY_WINDOW = 256  # MACs remembered per key (5 s of the busiest input, the 50 Hz feedback)


class ReplayGuard:
    """The MACs of one key's latest ``window`` messages: a second copy of one is a replay
    (every message of the rig differs from the one before it, by its time or its step, so
    a genuine message never repeats a MAC). Thread-safe."""

    def __init__(self, window: int = REPLAY_WINDOW) -> None:
        self.window = window
        self._recent: dict[bytes, None] = {}
        self._lock = threading.Lock()

    def replayed(self, mac: bytes) -> bool:
        """Whether ``mac`` was seen among the last ``window``; remembers it if not."""
        with self._lock:
            if mac in self._recent:
                return True
            self._recent[mac] = None
            if len(self._recent) > self.window:
                del self._recent[next(iter(self._recent))]
            return False
