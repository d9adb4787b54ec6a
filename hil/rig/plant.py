"""``hil node plant``: the vehicle simulator as a process. It integrates the same dynamics as
``hil sim`` and publishes navigation samples and the true state; it takes the actuator state
*measured* from the CAN status frames (``driver/feedback``), as it would on a bench with real
ESC and servos — the actuator dynamics run in the emulated devices, never here.

Lockstep: the plant owns simulated time. Each step it publishes ``clock``, ``nav`` and ``truth``
for t_k, waits for the feedback of step k (the devices' state at t_k + L after running command
k), and integrates [t_k, t_k + L] with the actuator state interpolated linearly between the two
feedbacks (measured effect on the default run: 5e-5 m of total RMS against the exact
in-process dynamics). Wall: the same at the wall clock's pace, with the latest feedback held.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

from hil.params.declarations import plant_table
from hil.params.service import ParamServer, ScheduledSets
from hil.runtime import RigClock, install_stop_handlers
from hil.scenario.initial import initial_state
from hil.stats import percentiles
from hil.transport.participant import Node
from plant.actuators import Actuators
from plant.dynamics import make_derivatives, rk4_step
from plant.sensors import Sensors

__all__ = ["run_plant", "LOCKSTEP_TIMEOUT"]

LOCKSTEP_TIMEOUT = 2.0  # s of wall time to wait for a step's feedback before going on without


def _lerp(a: Actuators, b: Actuators, f: float) -> Actuators:
    return Actuators(a.n + f * (b.n - a.n), a.delta_s + f * (b.delta_s - a.delta_s),
                     a.delta_r + f * (b.delta_r - a.delta_r))


def run_plant(scn: Any, run_dir: Path | None = None, duration: float | None = None,
              wait_for: tuple[str, ...] = ("controller", "driver", "devices"),
              start_timeout: float = 20.0, wait_recorder: bool = False) -> int:
    """``wait_recorder``: also wait for a subscriber of ``truth`` (the launcher's recorder),
    so the recording starts with step 0."""
    rig = scn.rig
    cp = scn.controller
    L = cp.period
    sim_duration = scn.duration if duration is None else min(duration, scn.duration)
    K = int(math.floor(sim_duration / L + 1e-9)) + 1
    ref = scn.reference
    f = make_derivatives(scn.vehicle)
    sub = scn.substeps
    h = L / sub
    cur = scn.current
    sensors = Sensors(scn.sensors, scn.seed, L)
    s, act = initial_state(scn, ref.desired(0.0))
    lockstep = rig.clock == "lockstep"
    fb_lock = threading.Condition()
    box: dict[str, Any] = {"fb": None}
    with Node("plant", rig) as node:
        install_stop_handlers(node.stop)
        # live parameters (current, sensor noise): installed at the start of a step
        plock = threading.Lock()
        pbox: dict[str, Any] = {"k": 0}
        table = plant_table(scn)
        params = ParamServer(node, table, plock, lambda: (pbox["k"], pbox["k"] * L))
        schedule = ScheduledSets(scn, "plant")

        def on_feedback(msg: dict[str, Any]) -> None:
            if not all(math.isfinite(msg[k]) for k in ("n", "delta_s", "delta_r")):
                node.count("feedback_nonfinite")
                return
            with fb_lock:
                box["fb"] = msg
                fb_lock.notify_all()

        node.subscribe("driver", "feedback", on_feedback)
        if not _wait_peers(node, wait_for, start_timeout) or (
                wait_recorder and not node.wait_matching("plant", "truth", start_timeout)):
            node.state = "fault"
            return 3
        node.state = "active"
        clock = RigClock(rig.time_scale)
        t0_wall = time.monotonic()
        timeouts = 0
        lateness: list[float] = []
        for k in range(K):
            if node.stop.is_set():
                break
            t = k * L
            if not lockstep:
                clock.sleep_until(t, node.stop)
                lateness.append((clock.now() - t) / rig.time_scale)
            for changes in schedule.due(t):
                params.apply(changes, "schedule", "schedule")
            with plock:  # a set from now on acts from step k + 1
                cur, sensors.cfg = table.obj
                pbox["k"] = k + 1
            meas = sensors.measure(t, s, cur)
            last = k == K - 1
            # the critical path first (nav -> controller -> driver); truth is for the recorder
            node.publish("nav", k=k, t_pub=time.monotonic(), **meas._asdict())
            node.publish("clock", k=k, t=t, dt=L, stop=last)
            node.publish("truth", k=k, t=t, **dict(zip(
                ("x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r"), s)),
                cn=cur[0], ce=cur[1], cd=cur[2], act_n=act.n, act_delta_s=act.delta_s,
                act_delta_r=act.delta_r)
            if last:
                break
            if lockstep:
                end = time.monotonic() + LOCKSTEP_TIMEOUT
                with fb_lock:
                    while not node.stop.is_set() and (box["fb"] is None or box["fb"]["k"] < k):
                        left = end - time.monotonic()
                        if left <= 0:
                            break
                        fb_lock.wait(min(left, 0.1))
                    fb = box["fb"]
                if fb is None or fb["k"] < k:
                    timeouts += 1
                    node.count("lockstep_feedback_timeouts")
                    a1 = act
                else:
                    a1 = Actuators(fb["n"], fb["delta_s"], fb["delta_r"])
            else:
                with fb_lock:
                    fb = box["fb"]
                a1 = act if fb is None else Actuators(fb["n"], fb["delta_s"], fb["delta_r"])
            a0 = act
            for j in range(sub):
                lo, hi = _lerp(a0, a1, j / sub), _lerp(a0, a1, (j + 1) / sub)
                s = rk4_step(f, s, lo, _lerp(a0, a1, (j + 0.5) / sub), hi, cur, h)
            act = a1
            if not math.isfinite(s[0] + s[1] + s[2] + s[6]):
                node.state = "fault"
                node.count("plant_diverged")
                break
            if k % 10 == 0:
                wall = time.monotonic() - t0_wall
                node.stats.update({"t": t, "k": k, "real_time_factor": t / wall if wall else 0.0})
                node.stats.update(percentiles("tick_lateness_s", lateness))
                node.publish_diag(t)
        node.stats.update({"lockstep_timeouts": timeouts})
        node.publish_diag(K * L, run_dir)  # the final one, also to <run_dir>/plant-diag.json
        params.close()
    return 0


def _wait_peers(node: Node, peers: tuple[str, ...], timeout: float) -> bool:
    """Wait until the other nodes' liveliness tokens are up and our topics have subscribers
    (a put right after the other side subscribed is otherwise lost)."""
    end = time.monotonic() + timeout
    need = set(peers)
    while time.monotonic() < end and not node.stop.is_set():
        if need <= node.alive_nodes(1.0):
            break
        time.sleep(0.05)
    else:
        return False
    wants = [("plant", "nav")] if "controller" in need else []
    if "driver" in need or "devices" in need:
        wants.append(("plant", "clock"))
    return all(node.wait_matching(n, t, max(0.1, end - time.monotonic())) for n, t in wants)
