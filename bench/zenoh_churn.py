"""A Zenoh trap, measured: `python bench/zenoh_churn.py [--trials 3] [--messages 4000]`.

Two sessions on loopback. One publishes ``x/cmd`` (CongestionControl.BLOCK, 1 kHz); the other
has a wildcard subscriber on ``x/**`` (what the launcher's recorder has on the rig's keys) and,
in the "churn" trials, a second subscriber on ``x/cmd`` declared and undeclared every 40 ms
(what the fault injector did around each flood). Counted: the messages the wildcard
subscriber never got. docs/environment.md ("the traps the code works around") cites the result;
hil/rig/faults.py declares its subscribers before the run for this reason.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hil.testing import reserve_ports  # noqa: E402


def _config(listen: list[str], connect: list[str]):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    return c


def trial(churn: bool, n: int) -> tuple[int, int]:
    """(messages the wildcard subscriber missed, churn cycles)."""
    import zenoh

    ep = f"tcp/127.0.0.1:{reserve_ports(1)}"
    pub_s = zenoh.open(_config([ep], []))
    sub_s = zenoh.open(_config([], [ep]))
    got: set[int] = set()
    stop = threading.Event()
    cycles = [0]
    try:
        sub_s.declare_subscriber("x/**", lambda s: got.add(int(s.payload.to_bytes())))
        pub = pub_s.declare_publisher("x/cmd", congestion_control=zenoh.CongestionControl.BLOCK)
        end = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.5)  # past the first-put trap (a put right after matching can be lost)

        def churner() -> None:
            while not stop.is_set():
                s = sub_s.declare_subscriber("x/cmd", lambda s: None)
                stop.wait(0.02)
                s.undeclare()
                cycles[0] += 1
                stop.wait(0.02)

        th = threading.Thread(target=churner, daemon=True)
        if churn:
            th.start()
        for i in range(n):
            pub.put(str(i).encode())
            time.sleep(0.001)
        end = time.monotonic() + 5.0
        while len(got) < n and time.monotonic() < end:
            time.sleep(0.05)
        stop.set()
        if churn:
            th.join()
    finally:
        sub_s.close()
        pub_s.close()
    return n - len(got), cycles[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--messages", type=int, default=4000)
    args = ap.parse_args()
    for churn in (False, True):
        for k in range(args.trials):
            lost, cycles = trial(churn, args.messages)
            print(f"{'churn' if churn else 'plain'} trial {k + 1}: {lost} of {args.messages} "
                  f"missed" + (f" ({cycles} declare/undeclare cycles)" if churn else ""),
                  flush=True)


if __name__ == "__main__":
    main()
