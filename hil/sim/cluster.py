"""Runs of a sweep on a Dask distributed cluster (``hil sweep --scheduler tcp://HOST:PORT``).

Each run is one Dask task: the same :func:`hil.sim.sweep.run_task` the local pool calls, so a
row is the same on a cluster as on this machine (compared with ``==``; only ``wall_s`` and
``cpu_s`` are the machine's). The client keeps at most :func:`window` tasks outstanding and
submits the next as one completes, so a sweep of 100,000 runs holds a few hundred futures, not
100,000, and hands each row to the caller as it arrives.

Same code everywhere: before the first task the client compares its :func:`fingerprint` (the
project's version, commit and a digest of its sources, Python, the machine and the versions of
the packages that make the numbers) with every worker's, and refuses the sweep naming the
workers that differ. Every task checks it again where it runs, so a worker that joins later
with other code stops the sweep too (:class:`VersionMismatch`, rows kept).

A worker that dies loses no row: the scheduler gives its tasks to another worker (and a task
whose run killed ``distributed.scheduler.allowed-failures`` workers comes back as an error row
naming ``KilledWorker``). Ctrl-C cancels the outstanding tasks.
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
import threading
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

__all__ = ["ClusterError", "VersionMismatch", "fingerprint", "check_address", "run_tasks",
           "window", "KEY_PACKAGES"]

# the packages whose versions make a run's numbers (or carry its task); the project's own
# code is compared by a digest of its files
KEY_PACKAGES = ("numpy", "scipy", "cantools", "python-can", "dronecan", "msgpack", "tomli-w",
                "dask", "distributed", "cloudpickle")
_PROJECT_PACKAGES = ("controller", "plant", "drivers", "hil")
_SOURCE_SUFFIXES = (".py", ".toml", ".dbc")
WORKER_WAIT_S = 120.0  # s: how long a sweep waits for the first worker of a cluster
CONNECT_TIMEOUT_S = 20.0


class ClusterError(RuntimeError):
    """The cluster cannot run this sweep (unreachable, no workers, other code); the message
    says which."""


class VersionMismatch(ClusterError):
    """Workers whose code or key package versions differ from the client's."""

    def __init__(self, workers: Mapping[str, Mapping[str, tuple[Any, Any]]]) -> None:
        self.workers = dict(workers)
        parts = []
        for name, diff in sorted(self.workers.items()):
            what = ", ".join(f"{k} {theirs!r} (here {ours!r})"
                             for k, (theirs, ours) in sorted(diff.items()))
            parts.append(f"{name}: {what}")
        super().__init__("workers run other code than this client, refused: "
                         + "; ".join(parts))


# --------------------------------------------------------------------------- same code


_fp_lock = threading.Lock()
_fp: dict[str, Any] | None = None


def _root() -> Path:
    import hil

    return Path(hil.__file__).resolve().parent.parent


def _commit(root: Path) -> str | None:
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def _source_digest(root: Path) -> str:
    """SHA-256 over the project's source files (path and content), sorted by path."""
    h = hashlib.sha256()
    for pkg in _PROJECT_PACKAGES:
        base = root / pkg
        for p in sorted(base.rglob("*")):
            if p.suffix in _SOURCE_SUFFIXES and p.is_file() and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(root)).encode() + b"\0")
                h.update(p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def fingerprint() -> dict[str, Any]:
    """What must be equal on the client and every worker (computed once per process)."""
    global _fp
    with _fp_lock:
        if _fp is None:
            root = _root()
            fp: dict[str, Any] = {
                "auv-hil": _version("auv-hil"), "commit": _commit(root),
                "source": _source_digest(root),
                "python": platform.python_version(), "machine": platform.machine(),
            }
            for pkg in KEY_PACKAGES:
                fp[pkg] = _version(pkg)
            _fp = fp
        return dict(_fp)


def _version(pkg: str) -> str | None:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def _diff(theirs: Mapping[str, Any], ours: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    # the commit is shown, not compared: a copy of the same sources without git is the same
    return {k: (theirs.get(k), v) for k, v in ours.items()
            if k != "commit" and theirs.get(k) != v}


def _worker_name() -> str:
    try:
        from distributed import get_worker

        w = get_worker()
        return f"{w.name} ({w.address})" if str(w.name) != w.address else str(w.address)
    except ValueError:  # not on a worker (a test calling the task in process)
        return "this process"


def checked_task(fn: Callable[..., dict[str, Any]], expected: Mapping[str, Any], *args: Any
                 ) -> dict[str, Any]:
    """The task a worker runs: ``fn(*args)`` if this worker's fingerprint is ``expected``,
    else ``{"__mismatch__": worker, "diff": ...}`` (the client stops the sweep)."""
    diff = _diff(fingerprint(), expected)
    if diff:
        return {"__mismatch__": _worker_name(), "diff": diff}
    return fn(*args)


def check_address(address: str) -> str:
    """``tcp://HOST:PORT`` (or another Dask scheme); raises :class:`ClusterError`."""
    from hil.scenario.loader import ScenarioError, check_scheduler

    try:
        if check_scheduler(address, "--scheduler") == "":
            raise ScenarioError("--scheduler: empty address")
    except ScenarioError as e:
        raise ClusterError(str(e)) from None
    return address


def connect(address: str, wait_workers_s: float = WORKER_WAIT_S) -> Any:
    """A client of the scheduler at ``address`` with at least one worker, whose workers all
    run this code (else :class:`ClusterError` / :class:`VersionMismatch`)."""
    from distributed import Client

    check_address(address)
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {e}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=wait_workers_s)
        except TimeoutError:
            raise ClusterError(f"the Dask scheduler at {address} has no worker "
                               f"(waited {wait_workers_s:g} s)") from None
        ours = fingerprint()
        theirs = client.run(fingerprint)
        names = {a: str(i.get("name", a)) for a, i in
                 client.scheduler_info(n_workers=-1)["workers"].items()}
        bad = {}
        for addr, fp in theirs.items():
            d = _diff(fp, ours)
            if d:
                name = names.get(addr, addr)
                bad[f"{name} ({addr})" if name != addr else addr] = d
        if bad:
            raise VersionMismatch(bad)
    except BaseException:
        client.close()
        raise
    return client


def cluster_threads(client: Any) -> tuple[int, list[str]]:
    """Worker threads in all and the workers' names."""
    info = client.scheduler_info(n_workers=-1)["workers"]
    return (sum(int(w.get("nthreads", 1)) for w in info.values()),
            sorted(str(w.get("name", a)) for a, w in info.items()))


def window(threads: int) -> int:
    """Tasks kept outstanding: enough to keep every thread busy while results travel."""
    return max(8, 4 * threads)


def run_tasks(client: Any, fn: Callable[..., dict[str, Any]], tasks: Iterable[Any],
              args_of: Callable[[Any], tuple[Any, ...]], take: Callable[[dict[str, Any]], None],
              error_row: Callable[[Any, BaseException], dict[str, Any]]) -> None:
    """Run ``fn(*args_of(task))`` for every task on the cluster, calling ``take`` with each
    row as it completes. A task that fails on the cluster (its workers died, it could not be
    sent) becomes ``error_row(task, exc)``. Raises :class:`VersionMismatch` when a worker
    that runs other code takes a task, KeyboardInterrupt on Ctrl-C; both cancel what is
    outstanding."""
    from distributed import as_completed

    expected = fingerprint()
    sweep_id = uuid.uuid4().hex[:12]
    it: Iterator[Any] = iter(tasks)
    pending: dict[Any, tuple[Any, Any]] = {}  # key -> (future, task)
    ac = as_completed(loop=client.loop)

    def submit_next() -> bool:
        task = next(it, None)
        if task is None:
            return False
        fut = client.submit(checked_task, fn, expected, *args_of(task),
                            key=f"hil-run-{sweep_id}-{task.index}", pure=False)
        pending[fut.key] = (fut, task)
        ac.add(fut)
        return True

    try:
        threads, _ = cluster_threads(client)
        for _ in range(window(threads)):
            if not submit_next():
                break
        for fut in ac:
            _, task = pending.pop(fut.key)
            try:
                row = fut.result()
            except Exception as e:  # KilledWorker, a task that could not be sent
                row = error_row(task, e)
            finally:
                fut.release()
            if "__mismatch__" in row:
                raise VersionMismatch({row["__mismatch__"]: row["diff"]})
            take(row)
            submit_next()
    except BaseException:
        if pending:
            client.cancel([f for f, _ in pending.values()], force=True)
        raise



