"""Benchmark of the in-process simulation (issue 2): `python bench/bench_sim.py`.

Real-time factor of the default scenario in `hil sim` (the loop only: scenario loading, the
reference table and writing files excluded), microseconds per controller step and per plant
step, and the integrator's accuracy against a 1 kHz RK4 solution of the same run.
"""

from __future__ import annotations

import statistics
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from controller.reference import Desired  # noqa: E402
from controller.tde import initial_memory, step  # noqa: E402
from hil.scenario.loader import load_scenario  # noqa: E402
from hil.sim.runner import run  # noqa: E402
from plant.actuators import Actuators, actuators_at  # noqa: E402
from plant.dynamics import make_derivatives, rk4_step  # noqa: E402
from plant.sensors import Measurement  # noqa: E402


def main(repeats: int = 15) -> None:
    scn = load_scenario("figure8")
    run(scn)  # warm-up
    walls = [run(scn).wall_time for _ in range(repeats)]
    res = run(scn)
    sim_t = float(res.columns["t"][-1])
    med = statistics.median(walls)
    best = min(walls)

    # controller step on recorded inputs
    c = res.columns
    k = len(c["t"]) // 2
    meas = Measurement(*(float(c["t"][k]),), *(float(c[f"meas_{f}"][k]) for f in Measurement._fields[1:]))
    ref = Desired(float(c["t"][k]), *(float(c[f"ref_{f}"][k]) for f in Desired._fields[1:]))
    cp = scn.controller
    mem = initial_memory(cp, n0=1300.0)
    for _ in range(200):
        _, _, mem = step(meas, ref, cp, mem)
    n = 20000
    ctrl_us = min(timeit.repeat(lambda: step(meas, ref, cp, mem), number=n, repeat=5)) / n * 1e6

    f = make_derivatives(scn.vehicle)
    s = tuple(float(c[k2][k]) for k2 in ("x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r"))
    a = Actuators(1300.0, -0.2, 0.01)
    cmd = Actuators(1350.0, -0.21, 0.02)
    h = 1.0 / scn.plant_rate
    ap = scn.actuators

    def plant_step():
        am = actuators_at(a, cmd, ap, 0.5 * h)
        a1 = actuators_at(a, cmd, ap, h)
        return rk4_step(f, s, a, am, a1, scn.current, h)

    plant_us = min(timeit.repeat(plant_step, number=n, repeat=5)) / n * 1e6

    fast = run(load_scenario("figure8", {"run": {"plant_rate": 1000.0}}))
    dev = float(np.sqrt(sum((fast.columns[q] - res.columns[q]) ** 2 for q in "xyz")).max())

    body = f"""
Default scenario `figure8` ({sim_t:.1f} s simulated, controller {1 / cp.period:g} Hz, RK4 plant at
{scn.plant_rate:g} Hz with exact actuator dynamics), {repeats} runs of `hil.sim.runner.run` after one warm-up;
the loop only (loading, the reference table and writing the run directory excluded).

| quantity | value | target |
|---|---|---|
| real-time factor, median of {repeats} | **{sim_t / med:,.0f}x** ({med * 1e3:.1f} ms per lap) | >= 1,500x |
| real-time factor, best run | {sim_t / best:,.0f}x ({best * 1e3:.1f} ms) | |
| controller step (`controller.tde.step`) | {ctrl_us:.1f} us | |
| plant step (RK4 + actuator dynamics, one {h * 1e3:.0f} ms step) | {plant_us:.1f} us | |
| max position deviation from a 1 kHz RK4 run of the same scenario | {dev * 1e3:.3f} mm | <= 10 mm |
| total RMS of that run (Table 1) | {res.summary['table1_rms_m']['total']:.4f} m | <= 0.15 m |

Reproduce: `python bench/bench_sim.py`.
"""
    print(body)
    write_section("sim", "In-process simulation (`hil sim`)", body)


if __name__ == "__main__":
    main()
