"""Junk-flood benchmark (issue 14): genuine commands under CAN bus load.

`python bench/bench_flood.py [--loads 0.3,0.6,0.9] [--seconds 6]`

For each target load: a 20 s `hil launch figure8 --clock wall`, and from 3 s of simulated
time on, ``--seconds`` of random standard-id frames (random length and payload, none on the
rig's own ids) from a separate process, paced at that fraction of the bus's bitrate
(`hil.testing.can_flood`). Reported: the junk load achieved (the sender's own bits over its
time, against the bitrate: the anchor of each row), the command frames the driver sent
against those the devices obeyed, the devices' watchdog trips, the junk frames the devices
received against those sent, and the most frames the devices took from the bus in one pass.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from hil.rig.recorder import read_mcap  # noqa: E402
from hil.rig.supervisor import launch  # noqa: E402
from hil.scenario.loader import load_scenario  # noqa: E402
from hil.testing import can_flood, isolated_rig  # noqa: E402

DEVICES = ("esc", "fin1", "fin2", "fin3", "fin4")


def _wait_sim_time(run_dir: Path, t_sim: float, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if any(topic.endswith("plant/truth") and m["t"] >= t_sim
                   for topic, _, m in read_mcap(run_dir / "run.mcap")):
                return
        except Exception:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the run did not reach t = {t_sim} s")


def one(load: float, seconds: float, seed: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="hil-flood-"))
    scn = load_scenario("figure8", {"run": {"duration": 20.0},
                                    "rig": {**isolated_rig(f"flood{seed}"), "clock": "wall"}})
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault(
        "res", launch(scn, tmp / "run", progress=False)), daemon=True)
    th.start()
    _wait_sim_time(tmp / "run", 3.0)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        flood = ex.submit(can_flood, dict(scn.rig.can), load, seconds, seed).result()
    th.join(timeout=120)
    s = out["res"].summary
    drv, dev = s["node_counters"]["driver"], s["node_counters"]["devices"]
    return {"target": load, "flood": flood, "ok": out["res"].ok,
            "sent": drv["frames.command"] + drv["frames.neutral"],
            "obeyed": sum(dev[f"rx.{d}.commands"] for d in DEVICES),
            "trips": sum(dev[f"watchdog.{d}.trips"] for d in DEVICES),
            "junk_received": dev["rx.unknown_id"],
            "peak": s["node_stats"]["devices"].get("drain_peak_frames", 0),
            "rms": s["table1_rms_m"]["total"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loads", default="0.3,0.6,0.9")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--no-doc", action="store_true")
    args = ap.parse_args()
    rows = []
    for i, load in enumerate(float(x) for x in args.loads.split(",")):
        r = one(load, args.seconds, 11 + i)
        f = r["flood"]
        rows.append(
            f"| {r['target']:.0%} | {f['load']:.1%} | {int(f['frames'])} | {int(r['sent'])} | "
            f"{int(r['obeyed'])} | {int(r['trips'])} | {int(r['junk_received'])} | "
            f"{int(r['peak'])} | {r['rms']:.4f} | {'yes' if r['ok'] else 'NO'} |")
        print(rows[-1], flush=True)
    body = f"""
`python bench/bench_flood.py --loads {args.loads} --seconds {args.seconds:g}`: a 20 s
`hil launch figure8 --clock wall` per row; from 3 s of simulated time, {args.seconds:g} s of
junk (random standard ids off the rig's DBC, random length and payload) from another process,
paced at the target share of the 1 Mbit/s bus (the rig's own traffic, about 300 frames/s, comes
on top). The anchor of each row is the load the junk achieved, measured by its sender.

| target | junk load achieved | junk frames | command frames sent (driver) | obeyed (devices) | device watchdog trips | junk received (devices) | most frames in one devices pass | total RMS, m | run ok |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    print(body)
    if not args.no_doc:
        write_section("flood", "CAN junk flood: genuine commands under bus load", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
