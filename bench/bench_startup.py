"""Start-up of the light commands: `python bench/bench_startup.py [--runs N]`.

Wall time of `hil --help`, `hil scenarios` and `hil param get controller` (no rig running,
a 0.05 s query timeout: what is left is start-up, the Zenoh session's open and the timeout),
each as a fresh `python3 -m hil ...` process, against the anchor `python3 -c pass` measured in
the same sitting, and which heavy packages each command imports (`-X importtime`). Target:
`hil --help` <= 0.3 s.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "cantools", "can", "zenoh", "pyarrow", "matplotlib", "dronecan",
         "controller", "plant", "drivers")
COMMANDS = {
    "python3 -c pass (anchor)": [sys.executable, "-c", "pass"],
    "hil --help": [sys.executable, "-m", "hil", "--help"],
    "hil scenarios": [sys.executable, "-m", "hil", "scenarios"],
    "hil param get controller (no rig, --timeout 0.05)": [
        sys.executable, "-m", "hil", "param", "get", "controller", "--timeout", "0.05",
        "--set", "rig.zenoh_port=47901"],
}


def wall(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=60)
    return time.perf_counter() - t0


def heavy_imports(argv: list[str]) -> list[str]:
    r = subprocess.run([argv[0], "-X", "importtime", *argv[1:]], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    top = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in r.stderr.splitlines()
           if line.startswith("import time:")}
    return [m for m in HEAVY if m in top]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    rows = []
    for name, argv in COMMANDS.items():
        wall(argv)  # warm the page cache
        ts = [wall(argv) for _ in range(args.runs)]
        rows.append((name, min(ts), statistics.median(ts), heavy_imports(argv)))
        print(f"{name}: best {min(ts):.3f} s, median {statistics.median(ts):.3f} s",
              file=sys.stderr)
    anchor = rows[0][1]
    lines = ["| command | best [s] | median [s] | best - anchor [s] | heavy imports |",
             "|---|---|---|---|---|"]
    for name, best, med, heavy in rows:
        lines.append(f"| `{name}` | {best:.3f} | {med:.3f} | {best - anchor:.3f} | "
                     f"{', '.join(heavy) or 'none'} |")
    try:
        load = open("/proc/loadavg").read().split()[:3]
    except OSError:
        load = ["?"]
    body = (f"Each command as a fresh process, {args.runs} runs after one warm-up; load average "
            f"{' '.join(load)}. Target: `hil --help` <= 0.3 s.\n\n" + "\n".join(lines) + "\n\n"
            "`hil param get` also opens a Zenoh session (a client waits up to 0.5 s for scouted "
            "peers) and waits its 0.05 s timeout for an answer nobody gives.")
    write_section("startup", "Start-up of the light commands", body)
    print(body)


if __name__ == "__main__":
    main()
