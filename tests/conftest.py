"""Suite-wide pytest set-up: the ``socketcan`` tests run on a real vcan0 — natively where the
kernel has one, otherwise inside a QEMU guest booted once per session (hil/vm/pytest_plugin.py)."""

pytest_plugins = ("hil.vm.pytest_plugin",)
