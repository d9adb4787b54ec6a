"""``hil vm prepare|run|status``: the throwaway QEMU guest with a real vcan0 (hil/vm/guest.py)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.vm import guest as vm

__all__ = ["add_parser"]


def _config(args: argparse.Namespace) -> vm.VmConfig:
    kw: dict[str, Any] = {}
    if getattr(args, "cache", None):
        kw["cache_dir"] = Path(args.cache)
    if getattr(args, "kernel_package", None):
        kw["kernel_package"] = args.kernel_package
    if getattr(args, "memory", None) is not None:
        kw["memory_mb"] = args.memory
    if getattr(args, "cpus", None) is not None:
        kw["cpus"] = args.cpus
    return vm.VmConfig(**kw)


def _user_error(e: Exception) -> Exception:
    from hil.cli.common import UserError

    return UserError(str(e))


def _cmd_prepare(args: argparse.Namespace) -> int:
    cfg = _config(args)
    t0 = time.monotonic()
    try:
        img = vm.prepare(cfg, force=args.force)
    except vm.VmError as e:
        raise _user_error(e) from e
    print(f"kernel {img.kernel_release} ({img.kernel_version}), busybox {img.busybox_version}")
    print(f"modules: {' '.join(img.modules)}")
    print(f"vmlinux {img.vmlinux}")
    print(f"initramfs {img.initramfs}")
    print(f"ready in {time.monotonic() - t0:.1f} s (cache {cfg.cache_dir})")
    return 0


def _env(items: list[str] | None) -> dict[str, str]:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise _user_error(ValueError(f"--env takes KEY=VALUE, got {item!r}"))
        out[key] = value
    return out


def _cmd_run(args: argparse.Namespace) -> int:
    argv = list(args.command)
    if argv and argv[0] == "--":
        argv = argv[1:]
    if not argv:
        raise _user_error(ValueError("no command given: hil vm run [OPTIONS] -- CMD [ARG ...]"))
    if not args.timeout > 0:
        raise _user_error(ValueError(f"--timeout must be positive, got {args.timeout}"))
    cfg = _config(args)
    own = args.results is None
    results = Path(args.results) if args.results else Path(tempfile.mkdtemp(prefix="hil-vm-"))
    try:
        try:
            img = vm.prepare(cfg) if args.prepare else vm.find_image(cfg)
            r = vm.run(img, argv, cfg=cfg, results_dir=results, timeout=args.timeout,
                       cwd=args.cwd, env=_env(args.env))
        except vm.VmError as e:
            raise _user_error(e) from e
        sys.stdout.write(r.stdout)
        sys.stderr.write(r.stderr)
        if args.console:
            sys.stderr.write(r.console)
        ready = f", guest ready at {r.guest_ready_s:.1f} s" if r.guest_ready_s else ""
        where = "" if own else f", results in {results}"
        if r.timed_out:
            print(f"hil vm: the guest was killed after {args.timeout:g} s (timeout){where}",
                  file=sys.stderr)
            return 124
        print(f"hil vm: exit {r.exit_code} in {r.wall_s:.1f} s{ready}{where}", file=sys.stderr)
        return int(r.exit_code if r.exit_code is not None else 1)
    finally:
        if own:
            shutil.rmtree(results, ignore_errors=True)


def _cmd_status(args: argparse.Namespace) -> int:
    s = vm.status(_config(args))
    if args.json:
        print(json.dumps(s, indent=2))
        return 0 if s["ready"] else 1
    print(f"cache {s['cache_dir']} (downloaded packages {s['debs_mb']} MB)")
    print(f"qemu {s['qemu'] or 'not found'}, accel {s['accel']}")
    for im in s["images"]:
        print(f"kernel {im['kernel_release']} ({im['kernel_version']}): {im['size_mb']} MB, "
              f"extracted in {im['prepare_s']} s at {im['prepared_at']}")
    print("ready" if s["ready"] else f"not ready: {s['reason']}")
    return 0 if s["ready"] else 1


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", help=f"cache directory (default {vm.default_cache_dir()})")
    p.add_argument("--kernel-package", help="Debian linux-image-* package (default: the one "
                                            "linux-image-amd64 depends on / newest prepared)")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vm`` and its subcommands on an ``add_subparsers()`` object."""
    p = subparsers.add_parser(
        "vm", help="a throwaway QEMU Linux guest with a real vcan0 (prepare, run, status)",
        description="A QEMU guest booted from Debian's stock kernel (extracted, not installed): "
                    "host filesystem read-only, one writable results folder, vcan0 and vcan1 "
                    "up, no network.")
    sub = p.add_subparsers(dest="vm_cmd", required=True, metavar="{prepare,run,status}")

    q = sub.add_parser("prepare", help="download and extract kernel and busybox, build the "
                                       "initramfs (cached)")
    _add_common(q)
    q.add_argument("--force", action="store_true", help="extract the kernel again")
    q.set_defaults(func=_cmd_prepare)

    q = sub.add_parser("run", help="run a command in a fresh guest; exit with its exit code")
    _add_common(q)
    q.add_argument("--timeout", type=float, default=300.0,
                   help="seconds before the guest is killed (default 300; exit 124)")
    q.add_argument("--results", help="the guest's writable folder (kept; default: a "
                                     "temporary one, removed afterwards)")
    q.add_argument("--cwd", help="working directory in the guest (default: the current one)")
    q.add_argument("--env", action="append", metavar="KEY=VALUE",
                   help="environment variable for the command (repeatable)")
    q.add_argument("--memory", type=int, help="guest RAM in MiB (default 1024)")
    q.add_argument("--cpus", type=int, help="virtual CPUs (default 2)")
    q.add_argument("--prepare", action="store_true", help="prepare first if needed")
    q.add_argument("--console", action="store_true", help="also print the serial console")
    q.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARG ...]")
    q.set_defaults(func=_cmd_run)

    q = sub.add_parser("status", help="what is prepared, whether a guest can run here")
    _add_common(q)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_cmd_status)
    return p
