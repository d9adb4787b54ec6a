"""hil vm (the QEMU guest with a real vcan0) and its pytest integration (hil/vm/pytest_plugin.py).

Three kinds of tests:
- the pure pieces (modinfo, module order, cpio, init script, QEMU command line, vmlinuz) and the
  host-side runner with a fake QEMU (timeouts, a hung guest killed by PID): no guest, fast
  (those that start a process — sh, a fake QEMU, a pytest — are marked ``slow``);
- one real guest boot through ``hil vm run``: exit code and output, the sandbox (read-only host
  root, one writable folder, only lo and vcan devices): skipped without a prepared guest
  (failed under ``--vm=require``);
- ``socketcan`` tests, which run on a real vcan0 (in the guest here): the driver and the
  emulated devices as two processes, and mutants of the socketcan shell that the behaviour
  suite must catch.
"""

from __future__ import annotations

import json
import lzma
import math
import multiprocessing
import os
import re
import stat
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from hil.testing import process_gone
from hil.vm import guest as vm
from hil.vm import pytest_plugin as vm_pytest

# ----------------------------------------------------------------------------- helpers


def _elf_with_modinfo(entries: list[bytes]) -> bytes:
    """A minimal ELF64 LE file: sections null, .modinfo, .shstrtab."""
    shstr = b"\0.modinfo\0.shstrtab\0"
    modinfo = b"\0".join(entries) + b"\0"
    data_off = 64
    shstr_off = data_off + len(modinfo)
    shoff = shstr_off + len(shstr)
    header = bytearray(64)
    header[:6] = b"\x7fELF\x02\x01"
    struct.pack_into("<Q", header, 0x28, shoff)
    struct.pack_into("<HHH", header, 0x3A, 64, 3, 2)

    def sh(name: int, off: int, size: int) -> bytes:
        return struct.pack("<IIQQQQIIQQ", name, 1, 0, 0, off, size, 0, 0, 1, 0)

    return (bytes(header) + modinfo + shstr + sh(0, 0, 0) + sh(1, data_off, len(modinfo))
            + sh(10, shstr_off, len(shstr)))


def _read_cpio(blob: bytes) -> list[tuple[str, int, bytes, tuple[int, int]]]:
    """(name, mode, data, (rdevmajor, rdevminor)) of a newc archive, checking alignment."""
    out, pos = [], 0
    while True:
        assert blob[pos:pos + 6] == b"070701" and pos % 4 == 0
        f = [int(blob[pos + 6 + 8 * i:pos + 14 + 8 * i], 16) for i in range(13)]
        mode, size, rmaj, rmin, namesize = f[1], f[6], f[9], f[10], f[11]
        name = blob[pos + 110:pos + 110 + namesize - 1].decode()
        assert blob[pos + 110 + namesize - 1] == 0
        pos += 110 + namesize
        pos += -pos % 4
        data = blob[pos:pos + size]
        pos += size
        pos += -pos % 4
        if name == "TRAILER!!!":
            assert pos == len(blob)
            return out
        out.append((name, mode, data, (rmaj, rmin)))


def _image(tmp_path: Path) -> vm.VmImage:
    (tmp_path / "vmlinux").write_bytes(b"")
    (tmp_path / "initramfs.cpio").write_bytes(b"")
    return vm.VmImage("6.1.0-0-amd64", "6.1.0-0", "1.35", tmp_path / "vmlinux",
                      tmp_path / "initramfs.cpio", ("vcan",), 0.0)


def _fake_qemu(tmp_path: Path, body: str) -> str:
    """A stand-in for qemu-system-x86_64: a shell script; ``$RES`` is the results folder
    taken from the kernel command line, as the real guest's init does."""
    p = tmp_path / "fake-qemu"
    p.write_text("#!/bin/sh\n"
                 "echo $$ > \"$FAKE_QEMU_PID\"\n"
                 "RES=$(echo \"$*\" | sed -n 's/.*hil.results=\\([^ ]*\\).*/\\1/p')\n" + body)
    p.chmod(0o755)
    return str(p)


# ----------------------------------------------------------------------------- pure pieces


def test_modinfo_reads_the_section():
    ko = _elf_with_modinfo([b"license=GPL", b"depends=can-dev,virtio", b"name=vcan",
                            b"alias=rtnl-link-vcan", b"alias=other"])
    info = vm.modinfo(ko)
    assert info["depends"] == ["can-dev,virtio"] and info["name"] == ["vcan"]
    assert info["alias"] == ["rtnl-link-vcan", "other"]
    with pytest.raises(ValueError, match="ELF64"):
        vm.modinfo(b"not an elf at all" * 8)
    no_modinfo = bytearray(ko)
    no_modinfo[ko.index(b".modinfo") + 1] = ord("X")
    with pytest.raises(ValueError, match="no .modinfo"):
        vm.modinfo(bytes(no_modinfo))
    with pytest.raises(ValueError, match="out of range"):
        vm.modinfo(ko[:80])


def test_load_order_dependencies_first():
    deps = {"vcan": ["can-dev"], "can_dev": [], "can-raw": ["can"], "can": [],
            "9p": ["9pnet", "netfs"], "9pnet": [], "netfs": ["fscache"], "fscache": []}
    order = vm.load_order(["can_raw", "vcan", "9p"], deps)
    assert order == ["can", "can_raw", "can_dev", "vcan", "9pnet", "fscache", "netfs", "9p"]
    assert vm.load_order(["9p"], deps, builtin=["netfs"]) == ["9pnet", "9p"]
    assert vm.load_order(["vcan", "vcan"], deps) == ["can_dev", "vcan"]
    with pytest.raises(ValueError, match="'virtio' not found \\(needed by vcan\\)"):
        vm.load_order(["vcan"], {"vcan": ["virtio"]})
    with pytest.raises(ValueError, match="cycle: a -> b -> a"):
        vm.load_order(["a"], {"a": ["b"], "b": ["a"]})


def test_cpio_newc_round_trip_and_deterministic():
    entries = [("bin", stat.S_IFDIR | 0o755, b""),
               ("bin/busybox", stat.S_IFREG | 0o755, b"\x7fELF" + bytes(13)),
               ("bin/sh", stat.S_IFLNK | 0o777, b"busybox"),
               ("dev/console", stat.S_IFCHR | 0o600, b"5:1"),
               ("init", stat.S_IFREG | 0o755, b"#!/bin/busybox sh\n")]
    blob = vm.cpio_newc(entries)
    assert blob == vm.cpio_newc(entries)
    back = _read_cpio(blob)
    assert [(n, m) for n, m, _, _ in back] == [(n, m) for n, m, _ in entries]
    assert back[1][2] == entries[1][2] and back[2][2] == b"busybox"
    assert back[3][2] == b"" and back[3][3] == (5, 1)


@pytest.mark.slow  # `sh -n` checks the script
def test_init_script_loads_modules_in_order_and_always_powers_off():
    mods = ["virtio", "9pnet", "9p", "can", "can_dev", "vcan"]
    text = vm.init_script(mods)
    assert text.startswith("#!/bin/busybox sh\n")
    lines = [ln for ln in text.splitlines() if ln.startswith("insmod ")]
    assert [ln.split("/")[2].split(".ko")[0] for ln in lines] == mods
    assert "|| die" in lines[0] and "poweroff -f" in text.split("die()")[1].split("}")[0]
    assert text.rstrip().splitlines()[-2:] == ["poweroff -f", "sleep 10"]
    assert "type vcan" in text and "ip link set lo up" in text
    for word in ("udhcpc", "dhcp", "eth0", "route add", "ifconfig"):  # no network set-up
        assert word not in text
    commands = {ln.split()[0] for ln in text.splitlines()
                if ln.split() and ln.split()[0] in ("mount", "umount", "mkdir", "insmod", "ip",
                                                     "chroot", "poweroff", "sync", "cut")}
    assert commands <= set(vm.APPLETS) and {"sed", "cat"} <= set(vm.APPLETS)
    r = subprocess.run(["sh", "-n"], input=text, text=True, capture_output=True, timeout=10)
    assert r.returncode == 0, r.stderr  # valid POSIX sh


@pytest.mark.slow  # runs the script with sh
def test_command_script_preserves_arguments_and_env(tmp_path):
    argv = [sys.executable, "-c", "import os, sys; print(sys.argv[1:], os.environ['X_Y'])",
            "a b", "it's", "$HOME", ""]
    (tmp_path / "cmd.sh").write_text(vm.command_script(argv, str(tmp_path), {"X_Y": "v 'q'"}))
    r = subprocess.run(["sh", str(tmp_path / "cmd.sh")], capture_output=True, text=True,
                       timeout=30, env={"PATH": os.environ["PATH"]})
    assert r.stdout.strip() == str(["a b", "it's", "$HOME", ""]) + " v 'q'"
    with pytest.raises(ValueError, match="no command"):
        vm.command_script([], "/", {})
    with pytest.raises(ValueError, match="variable name"):
        vm.command_script(["true"], "/", {"A-B": "1"})
    r = subprocess.run(["sh", "-c", vm.command_script(["true"], str(tmp_path / "nope"), {})],
                       capture_output=True, timeout=10)
    assert r.returncode == 125


def test_qemu_argv_no_network_read_only_root(tmp_path):
    img = _image(tmp_path)
    res = tmp_path / "a,b"
    argv = vm.qemu_argv(img, vm.VmConfig(), res, "tcg", rmem_max=4194304)
    joined = " ".join(argv)
    assert argv[argv.index("-nic") + 1] == "none" and "-nodefaults" in argv
    for word in ("-netdev", "-net ", "-device", "user,", "tap", "-nic user"):
        assert word not in joined
    virtfs = [argv[i + 1] for i, a in enumerate(argv) if a == "-virtfs"]
    assert len(virtfs) == 2
    assert virtfs[0].startswith("local,path=/,mount_tag=hostroot,") and "readonly=on" in virtfs[0]
    assert "readonly" not in virtfs[1] and f"path={tmp_path}/a,,b," in virtfs[1]  # comma doubled
    append = argv[argv.index("-append") + 1]
    assert f"hil.results={res}" in append and "hil.vcan=vcan0,vcan1" in append
    assert "hil.rmem_max=4194304" in append and "accel=tcg" in joined
    with pytest.raises(ValueError, match="whitespace"):
        vm.qemu_argv(img, vm.VmConfig(), tmp_path / "a b")
    with pytest.raises(ValueError, match="accel"):
        vm.qemu_argv(img, vm.VmConfig(), res, "hvf")


def test_kernel_from_vmlinuz():
    elf = b"\x7fELF" + bytes(range(256)) * 40
    blob = b"MZ setup" + b"\xfd7zXZ\x00 not really xz" + lzma.compress(elf) + b"\0" * 64
    assert vm.kernel_from_vmlinuz(blob) == elf
    with pytest.raises(ValueError, match="no xz"):
        vm.kernel_from_vmlinuz(b"MZ" + lzma.compress(b"not an elf"))


def test_kernel_package_from_apt_and_config_validation(tmp_path):
    out = "linux-image-amd64\n  Depends: linux-image-6.1.0-50-amd64\n"
    assert vm.kernel_package_from_apt(out) == "linux-image-6.1.0-50-amd64"
    with pytest.raises(ValueError, match="linux-image"):
        vm.kernel_package_from_apt("linux-image-amd64\n")
    for bad in ({"kernel_package": "bash"}, {"memory_mb": 64}, {"cpus": 0}, {"cpus": True},
                {"vcan": ("vcan0", "vcan0")}, {"vcan": ("lo",)}, {"vcan": ("a b",)},
                {"qemu": ""}):
        with pytest.raises(ValueError):
            vm.VmConfig(cache_dir=tmp_path, **bad)
    assert vm.VmConfig(cache_dir=tmp_path).vcan == ("vcan0", "vcan1")


def test_find_image_without_a_prepared_kernel_says_why(tmp_path):
    with pytest.raises(vm.VmUnavailable, match="hil vm prepare"):
        vm.find_image(vm.VmConfig(cache_dir=tmp_path))
    st = vm.status(vm.VmConfig(cache_dir=tmp_path))
    assert st["ready"] is False and st["images"] == [] and st["reason"]


def test_parse_report_outcomes():
    lines = [
        {"nodeid": "t::a", "when": "setup", "outcome": "passed", "duration": 0.1},
        {"nodeid": "t::a", "when": "call", "outcome": "passed", "duration": 0.5},
        {"nodeid": "t::a", "when": "teardown", "outcome": "passed", "duration": 0.1},
        {"nodeid": "t::b", "when": "setup", "outcome": "passed", "duration": 0.0},
        {"nodeid": "t::b", "when": "call", "outcome": "failed", "duration": 1.0,
         "longrepr": "E   assert 1 == 2"},
        {"nodeid": "t::c", "when": "setup", "outcome": "skipped", "duration": 0.0,
         "reason": "no vcan9"},
        {"nodeid": "t::d", "when": "call", "outcome": "passed", "duration": 0.0},
        {"nodeid": "t::d", "when": "teardown", "outcome": "failed", "duration": 0.0,
         "longrepr": "leaked"},
        {"collect_error": "t2.py", "longrepr": "ImportError"},
    ]
    text = "\n".join(json.dumps(x) for x in lines) + '\n{"nodeid": "t::e", "wh'  # cut off
    out = vm_pytest.parse_report(text)
    assert set(out) == {"t::a", "t::b", "t::c", "t::d"}
    assert out["t::a"] == vm_pytest.GuestOutcome("passed", "", pytest.approx(0.7))
    assert out["t::b"].outcome == "failed" and "assert 1 == 2" in out["t::b"].text
    assert "in the QEMU guest, call" in out["t::b"].text
    assert out["t::c"] == vm_pytest.GuestOutcome("skipped", "no vcan9", 0.0)
    assert out["t::d"].outcome == "failed" and "teardown" in out["t::d"].text


@pytest.mark.parametrize("argv, msg", [
    (["run"], "no command given"),
    (["run", "--"], "no command given"),
    (["run", "--timeout", "0", "--", "true"], "--timeout must be positive"),
    (["run", "--cpus", "0", "--", "true"], "cpus must be an integer"),
    (["run", "--memory", "64", "--", "true"], "memory_mb must be an integer"),
    (["run", "--env", "NOEQUALS", "--", "true"], "--env takes KEY=VALUE"),
    (["run", "--cache", "{tmp}", "--", "true"], "run `hil vm prepare`"),
    (["prepare", "--kernel-package", "bash"], "linux-image-*"),
])
def test_cli_user_errors_are_one_line(argv, msg, tmp_path, capsys):
    from hil.cli import main

    assert main(["vm", *[a.replace("{tmp}", str(tmp_path)) for a in argv]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and msg in err


def test_cli_status_of_an_empty_cache(tmp_path, capsys):
    from hil.cli import main

    assert main(["vm", "status", "--cache", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert f"cache {tmp_path}" in out and "not ready: no guest kernel prepared" in out
    assert main(["vm", "status", "--cache", str(tmp_path), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["ready"] is False


# ----------------------------------------------------------------------------- runner, fake QEMU


@pytest.mark.slow  # a fake QEMU process
def test_hung_guest_is_killed_by_pid(tmp_path, monkeypatch):
    pidfile = tmp_path / "pid"
    monkeypatch.setenv("FAKE_QEMU_PID", str(pidfile))
    qemu = _fake_qemu(tmp_path, "trap '' TERM INT\nwhile :; do sleep 0.1; done\n")
    t0 = time.monotonic()
    r = vm.run(_image(tmp_path), ["true"], cfg=vm.VmConfig(qemu=qemu, cache_dir=tmp_path),
               results_dir=tmp_path / "res", timeout=1.0)
    assert r.timed_out and r.exit_code is None
    assert 1.0 <= time.monotonic() - t0 < 10.0
    assert process_gone(int(pidfile.read_text()))


@pytest.mark.slow  # fake QEMU processes
def test_exit_code_and_output_come_from_the_results_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_QEMU_PID", str(tmp_path / "pid"))
    res = tmp_path / "res"
    res.mkdir()
    (res / "exit_code").write_text("99\n")  # a stale file from an earlier run is removed
    qemu = _fake_qemu(tmp_path, "grep -q 'exec true' \"$RES/cmd.sh\" || exit 0\n"
                                "echo out > \"$RES/stdout\"; echo err > \"$RES/stderr\"\n"
                                "echo 2.5 > \"$RES/guest_ready_s\"; echo 7 > \"$RES/exit_code\"\n"
                                "echo '[ 3.1] reboot: Power down'\n")
    r = vm.run(_image(tmp_path), ["true"], cfg=vm.VmConfig(qemu=qemu, cache_dir=tmp_path),
               results_dir=res, timeout=30.0)
    assert (r.exit_code, r.stdout, r.stderr, r.guest_ready_s) == (7, "out\n", "err\n", 2.5)
    assert "Power down" in r.console and not r.timed_out
    setup_fails = _fake_qemu(tmp_path, "echo 'hil-vm: setup failed: 9p host root'\n")
    with pytest.raises(vm.VmError, match="9p host root"):
        vm.run(_image(tmp_path), ["true"], cfg=vm.VmConfig(qemu=setup_fails, cache_dir=tmp_path),
               results_dir=res, timeout=30.0)
    with pytest.raises(vm.VmUnavailable, match="not found"):
        vm.run(_image(tmp_path), ["true"], cfg=vm.VmConfig(qemu="no-such-qemu-xyz"),
               results_dir=res)
    with pytest.raises(ValueError, match="timeout"):
        vm.run(_image(tmp_path), ["true"], results_dir=res, timeout=math.inf)


# ----------------------------------------------------------------------------- the plugin

_PLUGIN_CONFTEST = """
import os
pytest_plugins = ("hil.vm.pytest_plugin",)
if os.environ.get("HIL_VM_GUEST"):  # the fake guest below is this host: pretend vcan0 is up
    import hil.vm.pytest_plugin
    hil.vm.pytest_plugin.socketcan_available = lambda channel="vcan0": (True, "pretend")
"""
_PLUGIN_TESTS = """
import pytest

@pytest.mark.socketcan
def test_pass():
    pass

@pytest.mark.socketcan
def test_fail():
    assert 6 * 7 == 43

@pytest.mark.socketcan
def test_skip():
    pytest.skip("no vcan9")

def test_host_only():
    pass
"""


def _pytest_run(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    (tmp_path / "conftest.py").write_text(_PLUGIN_CONFTEST)
    (tmp_path / "test_x.py").write_text(_PLUGIN_TESTS)
    full = {k: v for k, v in os.environ.items()
            if k not in ("HIL_VM", "HIL_VM_GUEST", vm_pytest.REPORT_ENV)}
    full.update(HIL_VM_CACHE=str(tmp_path / "cache"), **env)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider",
                           "--rootdir", str(tmp_path), str(tmp_path / "test_x.py"), *args],
                          cwd=tmp_path, env=full, capture_output=True, text=True, timeout=120)


def _fake_prepared_guest(tmp_path: Path) -> str:
    """A cache with a (dummy) prepared kernel and a fake QEMU that runs the guest's command
    on this host, writing the exit code as the real guest's init does. Returns a PATH."""
    kdir = tmp_path / "cache" / "6.1.0-0-amd64"
    (kdir / "modules").mkdir(parents=True)
    (kdir / "modules" / "vcan.ko").write_bytes(b"ko")
    (kdir / "vmlinux").write_bytes(b"elf")
    (kdir / "manifest.json").write_text(json.dumps({
        "kernel_release": "6.1.0-0-amd64", "kernel_version": "6.1.0-0", "modules": ["vcan"],
        "prepare_s": 0.0}))
    (tmp_path / "cache" / "busybox" / "1.35").mkdir(parents=True)
    (tmp_path / "cache" / "busybox" / "1.35" / "busybox").write_bytes(b"bb")
    bindir = tmp_path / "bin"
    bindir.mkdir()
    q = bindir / "qemu-system-x86_64"
    q.write_text("#!/bin/sh\n"
                 "RES=$(echo \"$*\" | sed -n 's/.*hil.results=\\([^ ]*\\).*/\\1/p')\n"
                 "sh \"$RES/cmd.sh\" > \"$RES/stdout\" 2> \"$RES/stderr\"\n"
                 "echo $? > \"$RES/exit_code\"\n")
    q.chmod(0o755)
    return f"{bindir}:{os.environ['PATH']}"


@pytest.mark.slow  # a pytest process
def test_plugin_reports_each_guest_test_under_its_own_id(tmp_path):
    r = _pytest_run(tmp_path, PATH=_fake_prepared_guest(tmp_path))
    out = r.stdout
    assert r.returncode == 1, out + r.stderr
    assert re.search(r"PASSED .*test_x.py::test_pass", out)
    assert re.search(r"FAILED .*test_x.py::test_fail", out)
    assert re.search(r"SKIPPED .*in the QEMU guest: no vcan9", out)
    assert re.search(r"PASSED .*test_x.py::test_host_only", out)
    # the guest's own traceback, shown under the host's test id
    assert "[in the QEMU guest, call]" in out and "assert (6 * 7) == 43" in out
    assert "2 of 3 socketcan tests ran in the QEMU guest on a real vcan0 (Linux " \
           "6.1.0-0-amd64" in out and "1 failed, 1 passed, 1 skipped" in out


@pytest.mark.slow  # pytest processes
def test_plugin_without_a_guest_skips_or_fails_with_the_reason(tmp_path):
    r = _pytest_run(tmp_path)  # auto, nothing prepared
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(re.findall(r"SKIPPED .*no QEMU guest .*hil vm prepare", r.stdout)) == 3
    assert "3 socketcan tests skipped: socketcan vcan0 unavailable here" in r.stdout
    r = _pytest_run(tmp_path, "--vm=off")
    assert r.returncode == 0 and "the QEMU guest is off (--vm=off" in r.stdout
    r = _pytest_run(tmp_path, HIL_VM="require")
    assert r.returncode == 1 and len(re.findall(r"FAILED .*test_x.py::test_", r.stdout)) == 3
    assert "--vm=require: socketcan vcan0 unavailable here" in r.stdout
    r = _pytest_run(tmp_path, "-m", "not socketcan")
    assert r.returncode == 0 and "socketcan tests" not in r.stdout  # none selected
    r = _pytest_run(tmp_path, HIL_VM="sometimes")
    assert r.returncode != 0 and "HIL_VM must be one of" in r.stderr


# ----------------------------------------------------------------------------- one real guest


@pytest.mark.slow  # boots a QEMU guest
def test_guest_sandbox_through_hil_vm_run(request, tmp_path, capsys):
    """One boot: exit code and both streams come back; only lo and vcan devices exist; the
    host root is read-only (writes stay in the guest's overlay); the results folder is not."""
    vm_pytest.guest_image(request.config)
    from hil.cli import main

    probe = Path(__file__).resolve().parent / f".vm-probe-{uuid.uuid4().hex}"
    script = ("ls /sys/class/net; echo to-stderr >&2; "
              f"echo guest > {probe} && cat {probe}; "
              "grep ' / overlay ' /proc/mounts | cut -d' ' -f4 | cut -d, -f1-3; "
              "grep ' 9p ' /proc/mounts | cut -d' ' -f2,4 | cut -d, -f1; "
              "echo written > $HIL_VM_RESULTS/from-guest; exit 3")
    code = main(["vm", "run", "--timeout", "120", "--results", str(tmp_path), "--",
                 "sh", "-c", script])
    out, err = capsys.readouterr()
    assert code == 3, err
    lines = out.split()
    nets = lines[:lines.index("guest")]
    assert nets[0] == "lo" and set(nets[1:]) == {"vcan0", "vcan1"}, nets
    assert not probe.exists()  # the write went to the overlay, not to the host
    # the guest's root is an overlay: the host's root (9p, read-only) under a tmpfs
    assert lines[lines.index("guest") + 1] == "rw,relatime,lowerdir=/host"
    # the only 9p mount the command sees is the results folder, writable
    assert lines[lines.index("guest") + 2:lines.index("guest") + 4] == [str(tmp_path), "rw"]
    assert "to-stderr" in err and "hil vm: exit 3" in err
    assert (tmp_path / "from-guest").read_text() == "written\n"


# ----------------------------------------------------------------------------- socketcan


@pytest.mark.socketcan
@pytest.mark.parametrize("mutant", ["wrong_frame_id", "wrong_channel"])
def test_broken_socketcan_shell_fails_the_behaviour_suite(mutant, monkeypatch):
    """Mutants of the socketcan shell: the behaviour suite (tests/can_suite.py, which
    tests/test_canbus.py runs on every back-end) must fail."""
    from can_suite import BackendSuite

    from hil.transport.can import bus as canbus

    buses = []
    if mutant == "wrong_frame_id":
        send = canbus._PythonCanBackend.send
        monkeypatch.setattr(canbus._PythonCanBackend, "send",
                            lambda self, i, d, e: send(self, i ^ 0x001, d, e))
        channels = iter(["vcan0", "vcan0"])
        test = BackendSuite().test_round_trip_every_dbc_frame
    else:
        ok, why = canbus.socketcan_available("vcan1")
        if not ok:  # the guest has vcan1; a user's host may not
            pytest.skip(f"needs a second vcan: {why}")
        channels = iter(["vcan1", "vcan0"])  # the sender on another interface
        test = BackendSuite().test_own_frames_are_not_received

    def make_bus():
        bus = canbus.open_bus(canbus.BusConfig(interface="socketcan", channel=next(channels)))
        buses.append(bus)
        return bus

    try:
        with pytest.raises(AssertionError):
            test(make_bus)
    finally:
        for b in buses:
            b.close()


@pytest.mark.socketcan
def test_a_full_send_queue_on_vcan_is_counted_not_fatal():
    """A rate-limited queue (tbf, 20 kbit/s) on vcan1: a burst fills it and the kernel refuses
    frames with ENOBUFS. The bus counts each (send_queue_full, in send_errors), returns NaN
    for it, does not take the link for down, and sends again once the queue has drained."""
    import shutil as _sh

    from hil.testing import wait_for
    from hil.transport.can.bus import open_bus
    from hil.transport.can.config import BusConfig, socketcan_available

    ok, reason = socketcan_available("vcan1")
    tc = _sh.which("tc")
    if not ok or tc is None:
        pytest.skip(f"needs vcan1 and tc: {reason if not ok else 'no tc'}")
    qdisc = [tc, "qdisc", "add", "dev", "vcan1", "root", "tbf", "rate", "20kbit",
             "burst", "200", "limit", "400"]
    r = subprocess.run(qdisc, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        pytest.skip(f"no tbf queue on vcan1 here: {r.stderr.strip()}")
    try:
        with open_bus(BusConfig(interface="socketcan", channel="vcan1", pace=False)) as tx, \
                open_bus(BusConfig(interface="socketcan", channel="vcan1", pace=False)) as rx:
            sent = [tx.send(0x100, bytes([i % 256]) * 8) for i in range(200)]
            refused = sum(math.isnan(t) for t in sent)
            st = tx.stats()
            assert refused > 0 and st["send_queue_full"] == refused == st["send_errors"]
            assert not tx.link_down and st["link_downs"] == 0
            # drained (20 kbit/s: a few tenths of a second), it sends again
            last = [None]

            def sends_again():
                t = tx.send(0x1AB, b"\x01\x02")
                return not math.isnan(t)

            wait_for(sends_again, 30.0, "the queue drained: a send goes out")

            def heard():
                f = rx.recv(0.1)
                if f is not None and f.arbitration_id == 0x1AB:
                    last[0] = f
                return last[0] is not None

            wait_for(heard, 30.0, "the frame sent after the burst on the other socket")
            assert last[0].data == b"\x01\x02"
    finally:
        subprocess.run([tc, "qdisc", "del", "dev", "vcan1", "root"], capture_output=True,
                       timeout=60)


def _node_process(name: str, scenario: str, run_dir: str) -> None:
    """A forked child: the rig node ``name`` exactly as ``hil node NAME SCENARIO --run-dir``."""
    from hil.rig.devices import run_devices
    from hil.rig.driver import run_driver
    from hil.scenario.loader import load_scenario

    run = run_driver if name == "driver" else run_devices
    code = run(load_scenario(scenario), Path(run_dir))
    if code:
        raise SystemExit(code)


def _watch_iff_up(channel: str, flips: list, stop: threading.Event) -> None:
    """Append (time.monotonic(), up) each time IFF_UP of ``channel`` changes (every 2 ms)."""
    path = Path(f"/sys/class/net/{channel}/flags")
    last = None
    while not stop.is_set():
        up = bool(int(path.read_text(), 16) & 0x1)
        if up != last:
            flips.append((time.monotonic(), up))
            last = up
        time.sleep(0.002)


def _error_frames(channel: str, classes: tuple[int, ...]) -> None:
    """Error frames on a socketcan interface, one per CAN_ERR_* class, through python-can's
    own socketcan (the id carries the class, CAN_ERR_FLAG set by python-can)."""
    import can

    with can.Bus(interface="socketcan", channel=channel) as raw:
        for cls in classes:
            raw.send(can.Message(arbitration_id=cls, is_error_frame=True, is_extended_id=False,
                                 data=bytes(8)))


def _settled_neutral(frames: list, ids: dict[str, int], tol: float = 0.02) -> bool:
    """The last frame of every FIN command is within ``tol`` rad of 0 and the last ESC
    setpoint at least 200 rev/min below the 1525 limit."""
    from drivers.codec import FrameDecoder

    last: dict[int, bytes] = {}
    for _, fr in frames:
        last[fr.arbitration_id] = fr.data
    want = [ids[f"FIN{k}_Command"] for k in (1, 2, 3, 4)] + [ids["ESC_Command"]]
    if not all(i in last for i in want):
        return False
    dec = FrameDecoder()
    vals = [dec.decode(i, last[i], 0.0) for i in want]
    if any(v is None for v in vals):
        return False
    return (all(abs(v.signals["Angle"]) < tol for v in vals[:4])
            and vals[4].signals["RPM_Setpoint"] < 1525.0 - 200.0)


@pytest.mark.socketcan
@pytest.mark.slow  # the driver and the devices as two processes
def test_driver_and_devices_as_processes_on_vcan0(tmp_path):
    """End to end on a real vcan0: the driver and the emulated devices as two processes, the
    test as the controller (Zenoh) and as a listener on the bus. Commands beyond the limits
    are limited, a NaN command is rejected, silence trips the watchdog to neutral, every frame
    passes checksum and counter checks, and the driver's capture reads back. Then the
    ``bus_down`` fault: the launcher's injector takes vcan0 down for 2 s under the flying
    driver and devices, then up; every process lives through it (the kernel's ENETDOWN on a
    socket is counted, not raised), both report bus_down within 0.5 s and the link back
    within 1 s of it (their <node>/bus events), the frames that could not go out are counted
    (and not captured as sent), the devices' watchdogs trip, and once the link is back the
    devices follow the driver's commands again. Error frames on the bus (bus-off, a
    controller problem, no ACK) are counted by the driver by kind. (One test: the nodes are
    forked, which must happen before this process has any Zenoh thread.)"""
    from drivers.codec import FrameDecoder, load_database
    from hil.results.rundir import write_scenario
    from hil.rig import faults as faults_module
    from hil.rig.faults import FaultInjector
    from hil.scenario.faults import parse_faults
    from hil.scenario.initial import initial_state
    from hil.scenario.loader import load_scenario
    from hil.testing import free_tcp_base, wait_for
    from hil.transport.can.bus import open_bus
    from hil.transport.can.capture import read_capture
    from hil.transport.can.config import BusConfig
    from hil.transport.participant import Participant

    rig = {"zenoh_port": free_tcp_base(4), "clock": "wall", "jitter": {"drop_prob": 0.0},
           "can": {"interface": "socketcan", "channel": "vcan0"}}
    scn = load_scenario("figure8", {"rig": rig})
    f = write_scenario(tmp_path, scn.raw)
    db = load_database()
    ids = {m.name: m.frame_id for m in db.messages}
    driver_ids = {ids[n] for n in ("ESC_Command", "FIN1_Command", "FIN2_Command",
                                   "FIN3_Command", "FIN4_Command", "Driver_Heartbeat")}
    lim = scn.controller
    frames: list = []
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            fr = bus.recv(0.05)
            if fr is not None:  # when it reached the socket (the kernel's stamp): the
                # emulated guest may read it a third of a second later
                frames.append((time.monotonic() - fr.age, fr))

    # The nodes are the shells `hil node devices|driver` runs, forked from this process after
    # it imported them: a fresh interpreter would spend ~30 s of the guest's emulated CPU on
    # importing scipy (the trim solve of the initial actuator state). Fork before any thread.
    initial_state(scn, scn.reference.desired(0.0))
    bus = open_bus(BusConfig(interface="socketcan", channel="vcan0", pace=False))  # hears all
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_node_process, args=(name, str(f), str(tmp_path)),
                         name=name) for name in ("devices", "driver")]
    for p in procs:
        p.start()
    th = threading.Thread(target=listen, daemon=True)
    th.start()
    cmd = dict(k=0, t=0.0, t_ref=0.0, n=1800.0, delta_s=0.4, delta_r=-0.4, ex=0.0, ey=0.0, ez=0.0,
               h_u=0.0, h_q=0.0, h_r=0.0, hf_u=0.0, hf_q=0.0, hf_r=0.0, tau_u=0.0, tau_q=0.0,
               tau_r=0.0, status=0, t_nav_pub=0.0)
    (down,) = parse_faults([{"t": 0.0, "kind": "bus_down", "duration": 2.0}])
    marks: dict[str, float] = {}
    link_events: list = []
    flips: list = []  # (time.monotonic(), IFF_UP) at each change of vcan0's flags
    link = faults_module._link

    def timed_link(channel, state):  # when the link really went down, and came up
        marks[f"{state}_asked"] = time.monotonic()
        if state == "up":
            marks["up"] = time.monotonic()
        link(channel, state)
        if state == "down":
            marks["down"] = time.monotonic()

    try:
        with Participant("controller", scn.rig) as node:
            for who in ("driver", "devices"):
                node.subscribe(who, "bus", lambda m, who=who: link_events.append((who, m)))
            assert node.wait_matching("controller", "command", 90.0), "driver never subscribed"
            wait_for(lambda: any(fr.arbitration_id == ids["ESC_Status"] for _, fr in frames),
                     120.0, "the devices' first ESC_Status on the bus", poll=0.1)
            for k in range(10):  # 1 s of commands beyond every limit, one of them NaN
                node.publish("command", {**cmd, "k": k, "t": 0.1 * k,  # stamped as the plant
                                         "t_nav_pub": time.monotonic(),  # stamps nav
                                         "n": math.nan if k == 5 else cmd["n"]})
                # a controller's 10 Hz: the thruster ramps at its rate limit in real time
                time.sleep(0.1)
            # the controller falls silent: watchdog (0.3 s) -> neutral, fins ramp to 0 and
            # the thruster ramps down; wait for that on the bus (the guest's CPU is slow)
            wait_for(lambda: _settled_neutral(list(frames), ids), 90.0,
                     "neutral on the bus (fins at 0, the thruster ramped down)", poll=0.1)
            assert all(p.is_alive() for p in procs), "a node died"
            _error_frames("vcan0", (0x040, 0x004, 0x020))  # bus-off, controller, no ACK
            cut = len(frames)  # the frames above are checked below; then the bus_down fault
            inj = FaultInjector((down,), node.session, scn.rig, lambda n: None, lambda: 1e9,
                                threading.Event())
            faults_module._link = timed_link
            # when the kernel really took the link down and up (ip itself takes most of a
            # second to run in the emulated guest): IFF_UP of the interface, watched
            watch = threading.Thread(target=_watch_iff_up, args=("vcan0", flips, stop),
                                     daemon=True)
            watch.start()
            fire = threading.Thread(target=inj._fire, args=(down,), daemon=True)
            k = 10
            for i in range(50):  # 5 s of valid commands at 10 Hz: the link is down from 1 s to 3 s
                if i == 10:
                    fire.start()
                node.publish("command", {**cmd, "k": k + i, "t": 0.1 * (k + i), "n": 800.0,
                                         "delta_s": 0.1, "delta_r": -0.1,
                                         "t_nav_pub": time.monotonic()})
                time.sleep(0.1)
            fire.join(timeout=30)
            inj.finish()
            assert inj.errors == [] and {"down", "up"} <= set(marks), (inj.errors, marks)
            assert all(p.is_alive() for p in procs), "a node died in the outage"
    finally:
        faults_module._link = link
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: the node stops, writes its counters and capture
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
                p.join(timeout=10)
        stop.set()
        th.join(timeout=2)
        listener = bus.stats()
        bus.close()
    assert [p.exitcode for p in procs] == [0, 0]
    frames, outage = frames[:cut], frames[cut:]

    # every frame on the wire: checksum and counter valid; no frame lost (no drops configured)
    dec = FrameDecoder()
    got = [(t, dec.decode(fr.arbitration_id, fr.data, t)) for t, fr in frames]
    assert frames and all(d is not None for _, d in got), dec.counters
    assert dec.counters["accepted"] == len(frames)
    for name, fid in ids.items():  # strictly consecutive on every id, heartbeat included
        seq = [d.signals["Counter"] for (_, fr), (_, d) in zip(frames, got)
               if fr.arbitration_id == fid]
        assert all((b - a) % 16 == 1 for a, b in zip(seq, seq[1:])), (name, seq)
    names = {d.name for _, d in got}
    assert {"ESC_Command", "FIN1_Command", "Driver_Heartbeat", "ESC_Status",
            "FIN4_Status"} <= names

    esc = [(t, d.signals["RPM_Setpoint"]) for t, d in got if d.name == "ESC_Command"]
    fins = [abs(d.signals["Angle"]) for _, d in got if d.name.endswith("_Command")
            and d.name.startswith("FIN")]
    n_max = lim.thruster.n_max
    assert max(n for _, n in esc) == pytest.approx(n_max, abs=1.0)  # limited, and reached
    assert max(fins) <= lim.fins.delta_max + 1e-3  # limited (DBC quantization)
    # after the driver's last switch to neutral_watchdog (heartbeat State 2) the commands
    # only ramp toward neutral: the thruster down at the rate limit, the fins to 0
    hb = [(t, d.signals["State"]) for t, d in got if d.name == "Driver_Heartbeat"]
    assert any(s == 1 for _, s in hb) and hb[-1][1] == 2, hb
    t_neutral = next(t for t, s in reversed(hb) if s != 2)
    after = [n for t, n in esc if t > t_neutral]
    assert after and all(b <= a + 1e-6 for a, b in zip(after, after[1:]))
    assert after[-1] < n_max - 200.0
    rpm = [d.signals for _, d in got if d.name == "ESC_Status"]
    assert max(s["RPM"] for s in rpm) > 1000.0  # the ESC followed the commands

    # the driver's counters and its capture
    c = json.loads((tmp_path / "driver-counters.json").read_text())["counters"]
    assert c["rejected.nonfinite"] == 1 and c["limits.thruster.magnitude"] >= 1
    assert c["watchdog.trips"] >= 1 and c["frames.neutral"] > 0
    assert c["rx.bad_checksum"] == 0 and c["rx.accepted"] > 0
    cap = read_capture(tmp_path / "can.log")
    off0 = time.time() - time.monotonic()
    cap_dec = FrameDecoder()
    bad = [(i, x) for i, x in enumerate(cap)
           if cap_dec.decode(x.arbitration_id, x.data, x.t) is None]
    twins = [(i, round(x.t - prev.t, 6), x.data.hex(), round(x.t - off0, 3))
             for i, x in bad for prev in [next((p for p in reversed(cap[:i])
                                                if p.arbitration_id == x.arbitration_id), x)]]
    assert not bad, (twins[:5], len(cap), dict(cap_dec.counters),
                     {k: round(v - off0, 3) for k, v in marks.items()})
    sent = [(x.arbitration_id, x.data) for x in cap if not x.is_rx]
    heard = [(fr.arbitration_id, fr.data) for _, fr in frames
             if fr.arbitration_id in driver_ids]
    # exactly the frames that went on the wire, in the wire's order (the driver sends and
    # writes its capture under one lock, from either of its two sending threads)
    assert sent and sent[:len(heard)] == heard

    # the bus_down fault
    assert listener["recv_errors"] >= 1  # a socket that only receives: ENETDOWN, counted
    assert not [fr for t, fr in outage if marks["down"] + 0.05 < t < marks["up"]]
    back = [dec.decode(fr.arbitration_id, fr.data, t) for t, fr in outage if t > marks["up"]]
    esc_cmd = [d.signals["RPM_Setpoint"] for d in back if d and d.name == "ESC_Command"]
    esc_st = [d.signals["RPM"] for d in back if d and d.name == "ESC_Status"]
    assert esc_cmd and max(esc_cmd) > 100.0  # the driver commands again once it is back
    assert esc_st and max(esc_st) > 100.0  # and the ESC follows
    drv = json.loads((tmp_path / "driver-counters.json").read_text())
    # a socket's one ENETDOWN goes to whichever call comes first (a node both sends and
    # receives); the frames it could not send are counted either way
    assert drv["bus"]["send_errors"] >= 1, drv["bus"]
    # the driver's capture holds only what went on the wire: nothing while the link was down
    off = time.time() - time.monotonic()  # the capture is in Unix time, as candump writes
    assert not [x for x in cap if not x.is_rx
                and marks["down"] + 0.05 < x.t - off < marks["up"]]
    devs = json.loads((tmp_path / "devices-diag.json").read_text())
    assert devs["stats"]["bus.send_errors"] >= 1, devs["stats"]
    assert devs["counters"]["watchdog.esc.trips"] >= 1  # no command for 2 s: safe output
    # both nodes said so: down within 0.5 s of the link going down, up within 1 s of it
    # coming back (their <node>/bus events, stamped in Unix time)
    off = time.time() - time.monotonic()
    went_down = next(t for t, up in flips if not up)
    came_up = next(t for t, up in flips if up and t > went_down)
    for who in ("driver", "devices"):
        ev = [m for w, m in link_events if w == who]
        told = [(m["state"], round(m["t_unix"] - off - went_down, 3),
                 round(m["down_s"], 3), m["reason"][:70]) for m in ev]
        assert [m["state"] for m in ev] == ["down", "up"], (who, told, flips)
        # within 0.5 s of the moment the kernel took the link down, within 1 s of it coming
        # back (IFF_UP as the watcher saw it, a few ms late at worst in the emulated guest),
        # and never before ip was asked to do either
        assert marks["down_asked"] <= ev[0]["t_unix"] - off <= went_down + 0.5, (who, told,
                                                                                 flips)
        assert marks["up_asked"] <= ev[1]["t_unix"] - off <= came_up + 1.0, (who, told, flips)
        assert "ENETDOWN" in ev[0]["reason"] and ev[1]["down_s"] >= 1.5
    # the error frames, by kind
    assert drv["bus"]["error_frames.bus_off"] == 1, drv["bus"]
    assert drv["bus"]["error_frames.controller"] == 1
    assert drv["bus"]["error_frames.no_ack"] == 1
    assert {x.arbitration_id for x in cap if x.is_rx} >= {ids["ESC_Status"], ids["FIN1_Status"]}

