"""A throwaway Linux guest (QEMU) with a real SocketCAN ``vcan0``, for hosts whose kernel has
no CAN (docs/environment.md, "No kernel CAN: the socketcan tests run in a QEMU guest").

:func:`prepare` builds, once, from Debian packages that are *extracted*, never installed
(``apt-get download`` + ``dpkg-deb -x``): the uncompressed kernel (booted through its PVH
entry, ≈ 3 s faster than ``vmlinuz``), the kernel modules for virtio-9p, overlayfs, CAN and
vcan in dependency order, and an initramfs of busybox-static, those modules and an ``/init``.
Everything is cached outside the repository, under ``$HIL_VM_CACHE`` or
``$XDG_CACHE_HOME/auv-hil/vm`` (default ``~/.cache/auv-hil/vm``), keyed by kernel release;
the initramfs is keyed by a hash of its content, so a change to the init script rebuilds
only it (in well under a second).

:func:`run` runs one command in a fresh guest and returns its exit code and output. The guest
sees the host's whole filesystem **read-only** (virtio-9p) under a tmpfs overlay (writes land
in guest memory and vanish), one writable folder (``results_dir``, at the same path as on the
host), ``lo`` and the vcan devices up, and **no network device** (``-nic none``). QEMU's own
exit status says nothing (always 0): the guest's init writes the command's exit code into the
results folder; a missing one is a setup failure (:class:`VmError`, with the console's tail).
Every wait has a timeout; a guest still running at its deadline is killed by its PID.

The pure pieces (:func:`modinfo`, :func:`load_order`, :func:`cpio_newc`, :func:`init_script`,
:func:`qemu_argv`, :func:`kernel_from_vmlinuz`) do no I/O and are unit-tested without QEMU.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import json
import lzma
import os
import re
import shlex
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

__all__ = [
    "VmError",
    "VmUnavailable",
    "VmConfig",
    "VmImage",
    "VmResult",
    "MODULES",
    "APPLETS",
    "default_cache_dir",
    "prepare",
    "find_image",
    "run",
    "status",
    "accel",
    "modinfo",
    "load_order",
    "cpio_newc",
    "init_script",
    "command_script",
    "qemu_argv",
    "kernel_from_vmlinuz",
    "kernel_package_from_apt",
]

# What the guest needs that Debian's kernel builds as modules; dependencies are resolved from
# each module's .modinfo (the .deb ships no modules.dep).
# sch_tbf: a rate-limiting queue on a vcan, so a test can fill a CAN send queue (ENOBUFS)
MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can_raw", "can_bcm", "vcan",
           "sch_tbf")
# busybox applets the init script uses (symlinks in the initramfs).
APPLETS = ("sh", "mount", "umount", "mkdir", "insmod", "ip", "chroot", "poweroff", "sync",
           "cat", "cut", "sed", "sleep", "ls")
KERNEL_META = "linux-image-amd64"  # Debian's meta package: depends on the current kernel
BUSYBOX_PACKAGE = "busybox-static"
INITRAMFS_FORMAT = 1  # bump when the layout changes in a way the content hash does not see
RESULT_FILES = ("cmd.sh", "stdout", "stderr", "exit_code", "console.log", "guest_ready_s",
                "guest_done_s")
DOWNLOAD_TIMEOUT = 900.0  # s per apt-get download
TOOL_TIMEOUT = 300.0  # s per dpkg-deb / apt-cache call
PASS_ENV = ("VIRTUAL_ENV", "CONDA_PREFIX", "PYTHONPATH")  # passed to the guest command
KILL_WAIT = 10.0  # s to wait for a killed QEMU to be reaped
_IFNAME = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
_XZ_MAGIC = b"\xfd7zXZ\x00"


class VmError(RuntimeError):
    """The guest could not be prepared or did not run the command (not: the command failed)."""


class VmUnavailable(VmError):
    """This host cannot run the guest (no QEMU, not Linux, nothing prepared); says why."""


def default_cache_dir() -> Path:
    """``$HIL_VM_CACHE``, else ``$XDG_CACHE_HOME/auv-hil/vm``, else ``~/.cache/auv-hil/vm``."""
    if os.environ.get("HIL_VM_CACHE"):
        return Path(os.environ["HIL_VM_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "auv-hil" / "vm"


@dataclass(frozen=True)
class VmConfig:
    """How to prepare and boot the guest; validated at construction.

    ``kernel_package``: a Debian ``linux-image-*`` package name; empty = the newest prepared
    kernel (:func:`find_image`) or, in :func:`prepare`, the one ``linux-image-amd64`` depends on.
    ``memory_mb`` guest RAM (MiB, also holds the overlay's writes), ``cpus`` virtual CPUs,
    ``vcan`` the vcan interfaces brought up, ``qemu`` the QEMU binary (name or path).
    """

    cache_dir: Path = field(default_factory=default_cache_dir)
    kernel_package: str = ""
    memory_mb: int = 1024
    cpus: int = 2
    vcan: tuple[str, ...] = ("vcan0", "vcan1")
    qemu: str = "qemu-system-x86_64"
    cpu: str = "max"

    def __post_init__(self) -> None:
        object.__setattr__(self, "cache_dir", Path(self.cache_dir).expanduser())
        if self.kernel_package and not re.fullmatch(r"linux-image-[A-Za-z0-9.+-]+",
                                                    self.kernel_package):
            raise ValueError(f"kernel_package must be a Debian linux-image-* package name, got "
                             f"{self.kernel_package!r}")
        for name, lo, hi in (("memory_mb", 256, 65536), ("cpus", 1, 64)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {v!r}")
        vcan = tuple(self.vcan)
        object.__setattr__(self, "vcan", vcan)
        for n in vcan:
            if not isinstance(n, str) or not _IFNAME.match(n) or n == "lo":
                raise ValueError(f"vcan names must be interface names such as vcan0, got {n!r}")
        if len(set(vcan)) != len(vcan):
            raise ValueError(f"vcan names must be distinct, got {vcan!r}")
        if not self.qemu or any(c.isspace() for c in self.qemu):
            raise ValueError(f"qemu must be a binary name or path, got {self.qemu!r}")


@dataclass(frozen=True)
class VmImage:
    """A prepared guest: what :func:`run` boots."""

    kernel_release: str  # e.g. 6.1.0-50-amd64 (the lib/modules directory name)
    kernel_version: str  # the Debian package version, e.g. 6.1.176-1
    busybox_version: str
    vmlinux: Path
    initramfs: Path
    modules: tuple[str, ...]  # load order
    prepare_s: float  # s the kernel extraction took when it was prepared


@dataclass(frozen=True)
class VmResult:
    """One guest run. ``exit_code`` is the command's (``None`` if it timed out)."""

    exit_code: int | None
    stdout: str
    stderr: str
    console: str  # the guest's serial console (kernel and init messages)
    results_dir: Path
    wall_s: float  # s from QEMU start to its exit (or kill)
    guest_ready_s: float | None  # guest uptime when the command started (boot + setup), s
    timed_out: bool = False


# --------------------------------------------------------------------------- pure pieces


def modinfo(ko: bytes) -> dict[str, list[str]]:
    """The ``.modinfo`` section of an ELF64 little-endian kernel module as key -> values."""
    if ko[:4] != b"\x7fELF" or ko[4] != 2 or ko[5] != 1:
        raise ValueError("not an ELF64 little-endian file")
    shoff, = struct.unpack_from("<Q", ko, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", ko, 0x3A)
    if shoff == 0 or shentsize < 64 or shstrndx >= shnum or shoff + shnum * shentsize > len(ko):
        raise ValueError("ELF section headers out of range")

    def section(i: int) -> tuple[int, int, int]:
        name, _typ, _flags, _addr, off, size = struct.unpack_from("<IIQQQQ", ko,
                                                                  shoff + i * shentsize)
        return name, off, size

    _, str_off, str_size = section(shstrndx)
    names = ko[str_off:str_off + str_size]
    for i in range(shnum):
        name, off, size = section(i)
        end = names.find(b"\0", name)
        if names[name:end] == b".modinfo":
            out: dict[str, list[str]] = {}
            for entry in ko[off:off + size].split(b"\0"):
                if b"=" in entry:
                    k, v = entry.decode("utf-8", "replace").split("=", 1)
                    out.setdefault(k, []).append(v)
            return out
    raise ValueError("no .modinfo section (not a kernel module)")


def _norm(name: str) -> str:
    return name.replace("-", "_")


def load_order(wanted: Iterable[str], depends: Mapping[str, Sequence[str]],
               builtin: Iterable[str] = ()) -> list[str]:
    """Modules to insmod for ``wanted``, each after its dependencies (names with ``-`` and
    ``_`` are the same module). ``depends`` maps every available module to its hard
    dependencies; ``builtin`` ones need no loading. A missing module or a cycle is an error."""
    deps = {_norm(k): [_norm(d) for d in v if d] for k, v in depends.items()}
    built = {_norm(b) for b in builtin}
    order: list[str] = []
    state: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(m: str, chain: tuple[str, ...]) -> None:
        if m in built or state.get(m) == 2:
            return
        if state.get(m) == 1:
            raise ValueError(f"module dependency cycle: {' -> '.join(chain + (m,))}")
        if m not in deps:
            raise ValueError(f"kernel module {m!r} not found"
                             + (f" (needed by {chain[-1]})" if chain else ""))
        state[m] = 1
        for d in deps[m]:
            visit(d, chain + (m,))
        state[m] = 2
        order.append(m)

    for w in wanted:
        visit(_norm(w), ())
    return order


def cpio_newc(entries: Iterable[tuple[str, int, bytes]]) -> bytes:
    """A cpio archive in the kernel's initramfs format (newc, ``070701``).

    ``entries``: (path without leading ``/``, mode incl. file type, data); for a symlink the
    data is its target, for a character device ``data`` is ``b"MAJOR:MINOR"``. Owner root,
    mtime 0, so the same entries give the same bytes."""
    out = bytearray()

    def pad() -> None:
        out.extend(b"\0" * (-len(out) % 4))

    ino = 1
    for path, mode, data in list(entries) + [("TRAILER!!!", 0, b"")]:
        rmaj = rmin = 0
        body = data
        if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
            rmaj, rmin = (int(x) for x in data.decode().split(":"))
            body = b""
        name = path.encode() + b"\0"
        fields = (ino, mode, 0, 0, 2 if stat.S_ISDIR(mode) else 1, 0, len(body), 0, 0, rmaj,
                  rmin, len(name), 0)
        out.extend(b"070701" + b"".join(b"%08X" % f for f in fields))
        out.extend(name)
        pad()
        out.extend(body)
        pad()
        ino += 1
    return bytes(out)


def init_script(modules: Sequence[str]) -> str:
    """The guest's ``/init`` (busybox sh, PID 1). Kernel command line: ``hil.results=PATH``
    (the writable share's path, also its mount point in the guest root), ``hil.vcan=a,b``,
    ``hil.rmem_max=BYTES`` (the host's ``net.core.rmem_max``, so socket buffers match it).
    It never returns: every path ends in ``poweroff -f`` (QEMU runs with ``-no-reboot``)."""
    loads = "\n".join(f"insmod /modules/{m}.ko || die 'insmod {m}'" for m in modules)
    return f"""#!/bin/busybox sh
# hil vm guest init (generated by hil/vm/guest.py): PID 1, ends in poweroff.
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
die() {{ echo "hil-vm: setup failed: $*"; sync; poweroff -f; sleep 10; }}
RESULTS=
VCAN=
RMEM_MAX=
for arg in $(cat /proc/cmdline); do
  case "$arg" in
    hil.results=*) RESULTS="${{arg#hil.results=}}" ;;
    hil.vcan=*) VCAN="${{arg#hil.vcan=}}" ;;
    hil.rmem_max=*) RMEM_MAX="${{arg#hil.rmem_max=}}" ;;
  esac
done
[ -n "$RESULTS" ] || die "no hil.results= on the kernel command line"
{loads}
O9P=trans=virtio,version=9p2000.L,msize=512000
mount -t 9p -o $O9P,ro,cache=loose hostroot /host || die "9p host root"
mount -t tmpfs -o mode=0755 tmpfs /rw || die "tmpfs"
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/host,upperdir=/rw/upper,workdir=/rw/work overlay /newroot \\
  || die "overlay"
R="/newroot$RESULTS"
mkdir -p "$R" || die "results mount point"
mount -t 9p -o $O9P,cache=none results "$R" || die "9p results"
mount -t proc proc /newroot/proc && mount -t sysfs sysfs /newroot/sys \\
  && mount -t devtmpfs devtmpfs /newroot/dev || die "proc/sys/dev"
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts devpts /newroot/dev/pts && mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm \\
  && mount -t tmpfs -o mode=0755 tmpfs /newroot/run || die "devpts/shm/run"
[ -n "$RMEM_MAX" ] && echo "$RMEM_MAX" > /proc/sys/net/core/rmem_max
ip link set lo up || die "lo"
for n in $(echo "$VCAN" | sed 's/,/ /g'); do
  ip link add dev "$n" type vcan && ip link set "$n" up || die "vcan $n"
done
cut -d' ' -f1 /proc/uptime > "$R/guest_ready_s"
chroot /newroot /bin/sh "$RESULTS/cmd.sh" < /dev/null > "$R/stdout" 2> "$R/stderr"
echo $? > "$R/exit_code"
cut -d' ' -f1 /proc/uptime > "$R/guest_done_s"
sync
umount "$R"
poweroff -f
sleep 10
"""


def command_script(argv: Sequence[str], cwd: str, env: Mapping[str, str]) -> str:
    """The ``cmd.sh`` the guest runs in the host root (with the host's ``/bin/sh``)."""
    if not argv:
        raise ValueError("no command given")
    lines = ["# written by hil vm run", f"cd {shlex.quote(cwd)} || exit 125"]
    for k, v in env.items():
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            raise ValueError(f"bad environment variable name {k!r}")
        lines.append(f"export {k}={shlex.quote(v)}")
    lines.append("exec " + " ".join(shlex.quote(a) for a in argv))
    return "\n".join(lines) + "\n"


def _qemu_path(p: Path) -> str:
    s = str(p)
    if any(c.isspace() for c in s):
        raise ValueError(f"path must not contain whitespace (it goes on the kernel command "
                         f"line): {s!r}")
    return s.replace(",", ",,")  # QEMU option syntax: a literal comma is doubled


def qemu_argv(image: VmImage, cfg: VmConfig, results_dir: Path, accel_name: str = "tcg",
              rmem_max: int | None = None) -> list[str]:
    """The QEMU command line: no network device (``-nic none``, ``-nodefaults``), the host
    root read-only over 9p, ``results_dir`` writable, serial console on stdout."""
    if accel_name not in ("tcg", "kvm"):
        raise ValueError(f"accel must be tcg or kvm, got {accel_name!r}")
    res = _qemu_path(results_dir)
    append = (f"console=ttyS0 quiet panic=-1 mitigations=off rdinit=/init "
              f"hil.results={results_dir} hil.vcan={','.join(cfg.vcan)}"
              + (f" hil.rmem_max={int(rmem_max)}" if rmem_max else ""))
    return [cfg.qemu, "-nodefaults", "-no-user-config",
            "-machine", f"pc,accel={accel_name}",
            "-cpu", cfg.cpu if accel_name == "tcg" else "host",
            "-m", str(cfg.memory_mb), "-smp", str(cfg.cpus),
            "-display", "none", "-serial", "stdio", "-monitor", "none", "-nic", "none",
            "-no-reboot",
            "-kernel", _qemu_path(image.vmlinux), "-initrd", _qemu_path(image.initramfs),
            "-append", append,
            "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,"
                       "multidevs=remap",
            "-virtfs", f"local,path={res},mount_tag=results,security_model=none,"
                       "multidevs=remap"]


def kernel_from_vmlinuz(vmlinuz: bytes) -> bytes:
    """The uncompressed ELF kernel inside a Debian (xz-compressed) bzImage."""
    start = 0
    while True:
        i = vmlinuz.find(_XZ_MAGIC, start)
        if i < 0:
            raise ValueError("no xz-compressed ELF kernel found in vmlinuz")
        try:
            out = lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(vmlinuz[i:])
        except lzma.LZMAError:
            out = b""
        if out[:4] == b"\x7fELF":
            return out
        start = i + 1


def kernel_package_from_apt(apt_cache_depends: str) -> str:
    """The ``linux-image-*`` package in ``apt-cache depends linux-image-amd64`` output."""
    m = re.search(r"Depends:\s*(linux-image-\d[A-Za-z0-9.+-]*)", apt_cache_depends)
    if not m:
        raise ValueError("apt-cache depends names no linux-image-<version> package")
    return m.group(1)


def accel() -> str:
    """``kvm`` only where a real KVM module is loaded (the nested kind here hangs a stock
    kernel), else ``tcg``."""
    real = any(Path(f"/sys/module/{m}").exists() for m in ("kvm_intel", "kvm_amd"))
    return "kvm" if real and os.access("/dev/kvm", os.R_OK | os.W_OK) else "tcg"


# --------------------------------------------------------------------------- preparation


def _tool(argv: Sequence[str], timeout: float, cwd: Path | None = None) -> str:
    if shutil.which(argv[0]) is None:
        raise VmUnavailable(f"{argv[0]} not found (a Debian/Ubuntu host is needed to prepare "
                            f"the guest)")
    try:
        r = subprocess.run(list(argv), cwd=cwd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise VmError(f"{' '.join(argv)} did not finish within {timeout:.0f} s") from None
    if r.returncode != 0:
        raise VmError(f"{' '.join(argv)} failed (exit {r.returncode}): "
                      f"{(r.stderr or r.stdout).strip()[-500:]}")
    return r.stdout


def _find_deb(debs: Path, package: str) -> Path | None:
    found = sorted(debs.glob(f"{package}_*.deb"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _get_deb(debs: Path, package: str, download: bool) -> Path:
    deb = _find_deb(debs, package)
    if deb is None:
        if not download:
            raise VmUnavailable(f"{package} is not in {debs}: run `hil vm prepare`")
        debs.mkdir(parents=True, exist_ok=True)
        _tool(["apt-get", "download", package], DOWNLOAD_TIMEOUT, cwd=debs)
        deb = _find_deb(debs, package)
        if deb is None:
            raise VmError(f"apt-get download {package} left no .deb in {debs}")
    return deb


class _Lock:
    """An exclusive lock on the cache (two sessions preparing at once)."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(path, "w")

    def __enter__(self) -> _Lock:
        fcntl.flock(self._fh, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: object) -> None:
        fcntl.flock(self._fh, fcntl.LOCK_UN)
        self._fh.close()


def _extract_kernel(deb: Path, dest: Path) -> None:
    """vmlinux + the module closure + manifest into ``dest`` (atomically)."""
    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix=".extract-", dir=dest.parent))
    try:
        root = tmp / "deb"
        _tool(["dpkg-deb", "-x", str(deb), str(root)], TOOL_TIMEOUT)
        version = _tool(["dpkg-deb", "-f", str(deb), "Version"], TOOL_TIMEOUT).strip()
        releases = [p.name for p in (root / "lib" / "modules").iterdir() if p.is_dir()]
        if len(releases) != 1:
            raise VmError(f"{deb.name}: expected one lib/modules/<release>, found {releases}")
        rel = releases[0]
        mdir = root / "lib" / "modules" / rel
        files = {_norm(p.name[:-3]): p for p in mdir.rglob("*.ko")}
        depends = {}
        for name, p in files.items():
            info = modinfo(p.read_bytes())
            depends[name] = [d for v in info.get("depends", []) for d in v.split(",") if d]
        builtin_file = mdir / "modules.builtin"
        builtin = [Path(line).name[:-3] for line in builtin_file.read_text().split()] \
            if builtin_file.exists() else []
        order = load_order(MODULES, depends, builtin)
        out = tmp / "image"
        (out / "modules").mkdir(parents=True)
        for m in order:
            shutil.copyfile(files[m], out / "modules" / f"{m}.ko")
        vmlinuz = root / "boot" / f"vmlinuz-{rel}"
        (out / "vmlinux").write_bytes(kernel_from_vmlinuz(vmlinuz.read_bytes()))
        manifest = {"kernel_release": rel, "kernel_version": version, "deb": deb.name,
                    "modules": order, "prepare_s": round(time.monotonic() - t0, 2),
                    "prepared_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        if dest.exists():
            shutil.rmtree(dest)
        os.rename(out, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _busybox(cache: Path, download: bool) -> tuple[Path, str]:
    bdir = cache / "busybox"
    found = sorted(bdir.glob("*/busybox"))
    if found:
        return found[-1], found[-1].parent.name
    deb = _get_deb(cache / "debs", BUSYBOX_PACKAGE, download)
    version = _tool(["dpkg-deb", "-f", str(deb), "Version"], TOOL_TIMEOUT).strip()
    safe = re.sub(r"[^A-Za-z0-9.+-]", "_", version.split(":", 1)[-1])  # no epoch
    tmp = Path(tempfile.mkdtemp(prefix=".busybox-", dir=cache))
    try:
        _tool(["dpkg-deb", "-x", str(deb), str(tmp)], TOOL_TIMEOUT)
        src = tmp / "bin" / "busybox"
        if not src.exists():
            raise VmError(f"{deb.name} has no bin/busybox")
        (bdir / safe).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, bdir / safe / "busybox")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return bdir / safe / "busybox", safe


def _initramfs(kdir: Path, modules: Sequence[str], busybox: Path) -> Path:
    bb = busybox.read_bytes()
    init = init_script(modules).encode()
    mods = [(m, (kdir / "modules" / f"{m}.ko").read_bytes()) for m in modules]
    h = hashlib.sha256(b"%d" % INITRAMFS_FORMAT + init + bb)
    for m, data in mods:
        h.update(m.encode() + data)
    path = kdir / f"initramfs-{h.hexdigest()[:12]}.cpio"
    if path.exists():
        return path
    d, f, x = stat.S_IFDIR | 0o755, stat.S_IFREG | 0o644, stat.S_IFREG | 0o755
    entries = [(p, d, b"") for p in ("bin", "dev", "proc", "sys", "host", "rw", "newroot",
                                      "modules")]
    entries.append(("dev/console", stat.S_IFCHR | 0o600, b"5:1"))
    entries.append(("bin/busybox", x, bb))
    entries += [(f"bin/{a}", stat.S_IFLNK | 0o777, b"busybox")
                for a in APPLETS]
    entries += [(f"modules/{m}.ko", f, data) for m, data in mods]
    entries.append(("init", x, init))
    for old in kdir.glob("initramfs-*.cpio"):
        old.unlink()
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(cpio_newc(entries))
    os.rename(tmp, path)
    return path


def _image(cache: Path, kdir: Path, download: bool) -> VmImage:
    manifest = json.loads((kdir / "manifest.json").read_text())
    busybox, bb_version = _busybox(cache, download)
    initramfs = _initramfs(kdir, manifest["modules"], busybox)
    return VmImage(kernel_release=manifest["kernel_release"],
                   kernel_version=manifest["kernel_version"], busybox_version=bb_version,
                   vmlinux=kdir / "vmlinux", initramfs=initramfs,
                   modules=tuple(manifest["modules"]), prepare_s=float(manifest["prepare_s"]))


def _has_modules(kdir: Path) -> bool:
    """A prepared kernel that has every module of MODULES (an older cache is extracted
    anew when MODULES grows)."""
    try:
        have = {_norm(m) for m in json.loads((kdir / "manifest.json").read_text())["modules"]}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return {_norm(m) for m in MODULES} <= have


def _release_of(package: str) -> str:
    return package[len("linux-image-"):]


def prepare(cfg: VmConfig | None = None, *, force: bool = False) -> VmImage:
    """Download (``apt-get download``) and extract (``dpkg-deb -x``) the kernel and
    busybox-static into the cache, once; build the initramfs. Nothing is installed."""
    cfg = cfg or VmConfig()
    cache = cfg.cache_dir
    cache.mkdir(parents=True, exist_ok=True)
    with _Lock(cache / ".lock"):
        pkg = cfg.kernel_package or kernel_package_from_apt(
            _tool(["apt-cache", "depends", KERNEL_META], TOOL_TIMEOUT))
        kdir = cache / _release_of(pkg)
        if force or not _has_modules(kdir):
            deb = _get_deb(cache / "debs", pkg, download=True)
            _extract_kernel(deb, kdir)
        return _image(cache, kdir, download=True)


def find_image(cfg: VmConfig | None = None) -> VmImage:
    """The prepared guest (``cfg.kernel_package``'s, or the newest prepared kernel) without
    downloading anything; :class:`VmUnavailable` saying why if there is none."""
    cfg = cfg or VmConfig()
    cache = cfg.cache_dir
    if cfg.kernel_package:
        kdirs = [cache / _release_of(cfg.kernel_package)]
    else:
        kdirs = sorted((p.parent for p in cache.glob("*/manifest.json")),
                       key=lambda p: p.stat().st_mtime)
    kdirs = [k for k in kdirs if (k / "manifest.json").exists()]
    if not kdirs:
        raise VmUnavailable(f"no guest kernel prepared in {cache}: run `hil vm prepare`")
    with _Lock(cache / ".lock"):
        return _image(cache, kdirs[-1], download=False)


# --------------------------------------------------------------------------- running


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    # PR_SET_PDEATHSIG: QEMU gets SIGKILL if the Python process that started it dies.
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def _host_rmem_max() -> int | None:
    try:
        return int(Path("/proc/sys/net/core/rmem_max").read_text())
    except (OSError, ValueError):
        return None


def _read(p: Path) -> str:
    try:
        return p.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def _float_or_none(s: str) -> float | None:
    try:
        return float(s.strip())
    except ValueError:
        return None


def run(image: VmImage, argv: Sequence[str], *, cfg: VmConfig | None = None,
        results_dir: str | os.PathLike[str], timeout: float = 300.0, cwd: str | None = None,
        env: Mapping[str, str] | None = None) -> VmResult:
    """Boot a fresh guest, run ``argv`` in the host root (``cwd``, default the current
    directory) with ``env`` added to a minimal environment (PATH, HOME, the Python
    environment's variables; ``HIL_VM_GUEST=1``, ``HIL_VM_RESULTS``), power off; at most
    ``timeout`` s
    of wall time, after which the guest is killed (``timed_out``, ``exit_code`` None).

    ``results_dir`` (created if needed) is the guest's one writable host folder; this run's
    files in it (``RESULT_FILES``) are replaced. :class:`VmError` if the guest never ran the
    command (console tail in the message)."""
    cfg = cfg or VmConfig()
    if not (isinstance(timeout, (int, float)) and 0 < timeout < float("inf")):
        raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
    if not sys.platform.startswith("linux"):
        raise VmUnavailable(f"the guest needs a Linux host (this is {sys.platform})")
    if shutil.which(cfg.qemu) is None:
        raise VmUnavailable(f"{cfg.qemu} not found: apt-get install --no-install-recommends "
                            f"qemu-system-x86")
    res = Path(results_dir).resolve()
    res.mkdir(parents=True, exist_ok=True)
    for name in RESULT_FILES:
        (res / name).unlink(missing_ok=True)
    # a minimal environment; PATH and the Python environment's variables are the caller's,
    # so the same commands resolve (the guest sees the same filesystem)
    base_env = {"PATH": os.environ.get("PATH") or "/usr/local/bin:/usr/bin:/bin",
                "HOME": str(Path.home()), "LANG": "C.UTF-8", "TERM": "dumb",
                **{k: v for k, v in os.environ.items() if k in PASS_ENV or k.startswith("PYENV_")},
                "HIL_VM_GUEST": "1", "HIL_VM_RESULTS": str(res)}
    (res / "cmd.sh").write_text(command_script(argv, cwd or os.getcwd(),
                                               {**base_env, **(env or {})}))
    qargv = qemu_argv(image, cfg, res, accel(), _host_rmem_max())
    t0 = time.monotonic()
    timed_out = False
    with open(res / "console.log", "wb") as console:
        proc = subprocess.Popen(qargv, stdin=subprocess.DEVNULL, stdout=console,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                preexec_fn=_die_with_parent)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            if proc.poll() is None:  # timed out, or interrupted (Ctrl-C, pytest-timeout)
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=KILL_WAIT)
    wall = time.monotonic() - t0
    console_text = _read(res / "console.log")
    code_text = _read(res / "exit_code").strip()
    out = VmResult(exit_code=None, stdout=_read(res / "stdout"), stderr=_read(res / "stderr"),
                   console=console_text, results_dir=res, wall_s=wall,
                   guest_ready_s=_float_or_none(_read(res / "guest_ready_s")),
                   timed_out=timed_out)
    if timed_out:
        return out
    if not code_text.isdigit():
        tail = "\n".join(console_text.strip().splitlines()[-15:])
        raise VmError(f"the guest did not run the command (QEMU exit {proc.returncode}, no "
                      f"exit code in {res}); console:\n{tail}")
    return VmResult(**{**out.__dict__, "exit_code": int(code_text)})


def status(cfg: VmConfig | None = None) -> dict:
    """What is prepared and whether a guest can run here (no download, no boot)."""
    cfg = cfg or VmConfig()
    qemu = shutil.which(cfg.qemu)
    out: dict = {"cache_dir": str(cfg.cache_dir), "qemu": qemu, "accel": accel(),
                 "images": [], "ready": False, "reason": ""}
    for m in sorted(cfg.cache_dir.glob("*/manifest.json")):
        info = json.loads(m.read_text())
        size = sum(p.stat().st_size for p in m.parent.rglob("*") if p.is_file())
        out["images"].append({**info, "dir": str(m.parent), "size_mb": round(size / 1e6, 1)})
    debs = cfg.cache_dir / "debs"
    out["debs_mb"] = round(sum(p.stat().st_size for p in debs.glob("*.deb")) / 1e6, 1) \
        if debs.exists() else 0.0
    try:
        if qemu is None:
            raise VmUnavailable(f"{cfg.qemu} not found")
        img = find_image(cfg)
        out.update(ready=True, kernel_release=img.kernel_release, initramfs=str(img.initramfs))
    except VmError as e:
        out["reason"] = str(e)
    return out
