"""Suite-wide pytest set-up and the fixtures tests share.

- The ``socketcan`` tests run on a real vcan0 — natively where the kernel has one, otherwise
  inside a QEMU guest booted once per session (hil/vm/pytest_plugin.py).
- Ports and CAN groups per test that cannot race (``rig_ports``; hil/testing.py).
- Processes a test starts are ended by PID at teardown (``procs``); a launched rig
  (``running_rig``) is one of them.
- Waiting is for an event with a generous deadline (``wait_for``), never a bare sleep.
- A test that leaves a CAN bus of this process open fails (python-can's
  ``check_unclosed_virtual_channel`` idea).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import pytest

from hil.testing import as_sets, isolated_rig, wait_for
from hil.transport.can.bus import open_buses

pytest_plugins = ("hil.vm.pytest_plugin",)

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


@pytest.fixture(name="wait_for")
def _wait_for_fixture() -> Callable[..., Any]:
    return wait_for


@pytest.fixture
def rig_ports(request: pytest.FixtureRequest) -> dict[str, Any]:
    """``rig`` overrides with this test's own Zenoh ports and CAN group."""
    return isolated_rig(request.node.nodeid)


class Procs:
    """Processes started by a test, each ended by its PID at teardown (SIGTERM, then SIGKILL
    after ``grace``)."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []

    def start(self, argv: list[str], log: Path | None = None, **kw: Any) -> subprocess.Popen:
        out = open(log, "wb") if log is not None else subprocess.DEVNULL
        try:
            p = subprocess.Popen(argv, stdout=kw.pop("stdout", out),
                                 stderr=kw.pop("stderr", subprocess.STDOUT),
                                 env=kw.pop("env", ENV), cwd=kw.pop("cwd", ROOT), **kw)
        finally:
            if log is not None:
                out.close()  # type: ignore[union-attr]
        self.started.append(p)
        return p

    def hil(self, *args: str, log: Path | None = None, **kw: Any) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "hil", *args], log, **kw)

    def stop(self, grace: float = 20.0) -> None:
        for p in self.started:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.started:
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)


@pytest.fixture
def procs() -> Any:
    ps = Procs()
    try:
        yield ps
    finally:
        ps.stop()


def _all_alive(rig: Any) -> bool:
    from hil.rig.monitor import collect

    snap = collect(rig, 0.5)
    return {"plant", "controller", "driver", "devices"} <= set(snap["nodes_alive"]) \
        and bool(snap["topics"]["plant/nav"]["rate_hz"])


@pytest.fixture(scope="module")
def running_rig(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A real lockstep ``hil launch`` on its own ports, running while the module's tests look
    at it: long in simulated time (lockstep runs at ~20-30x real time here), up (all four
    nodes alive and the plant stepping) before the first test, stopped by PID after the last."""
    from hil.scenario.files import load_rig

    out = tmp_path_factory.mktemp("rig")
    rig_over = isolated_rig(out.name)
    ps = Procs()
    try:
        proc = ps.hil("launch", "figure8", "--quiet", "--duration", "1200", "--no-plots",
                      "--out", str(out), *sum((["--set", s] for s in as_sets(rig_over)), []),
                      log=out / "launch.out")
        scen = out / "scenario.toml"
        wait_for(lambda: scen.exists() or proc.poll() is not None, 60.0, "scenario.toml")
        assert proc.poll() is None, (out / "launch.out").read_text()
        rig = load_rig(scen)
        wait_for(lambda: _all_alive(rig), 60.0, "all four nodes alive and the plant stepping",
                 poll=0.0)
        yield SimpleNamespace(proc=proc, out=out, scenario=scen, rig=rig,
                              base=rig_over["zenoh_port"])
    finally:
        ps.stop()


@pytest.fixture(autouse=True)
def _no_bus_left_open() -> Any:
    before = {id(b) for b in open_buses()}
    yield
    left = [b for b in open_buses() if id(b) not in before]
    for b in left:
        b.close()
    assert not left, f"the test left {len(left)} CAN bus(es) open: {left}"


@pytest.hookimpl(tryfirst=True)  # before `-m` selects: `pytest -m "not slow"` boots no guest
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A socketcan test needs a real vcan0 (a QEMU guest to boot here): slow, like every test
    that starts a process."""
    for item in items:
        if item.get_closest_marker("socketcan") is not None \
                and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)
