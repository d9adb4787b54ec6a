"""``hil secure init``: write a secure profile's secrets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.transport.secure import RIG_USER, init_profile


def add_parser(subparsers: Any) -> Any:
    p = subparsers.add_parser(
        "secure", help="make a secure profile: mutual TLS, deny by default, only the tuner sets",
        description="Write a secure profile into DIR (keep it outside the repository): its own "
                    "certificate authority and one credentials file per user (private key, "
                    "certificate, CA; mode 0600). Run the rig with --set rig.secure=DIR: every "
                    "link is mutual TLS and each node denies by default — the rig user runs "
                    "the rig, read-only users only watch, the tuning user also sets "
                    "parameters. Clients take --credentials DIR/USER.credentials (or "
                    "$HIL_ZENOH_CREDENTIALS).")
    p.add_argument("action", choices=("init",))
    p.add_argument("directory")
    p.add_argument("--tuner", default="tuner", help="the tuning user (default: tuner)")
    p.add_argument("--viewer", action="append", help="a read-only user (default: viewer)")
    p.add_argument("--force", action="store_true", help="replace existing passwords")

    def run(args: Any) -> int:
        prof = init_profile(args.directory, args.tuner, tuple(args.viewer or ("viewer",)),
                            args.force)
        d = Path(args.directory)
        users = [RIG_USER, prof['tuner'], *prof['read_only']]
        print(f"wrote {d}/ca.pem and {', '.join(f'{u}.credentials' for u in users)} "
              f"(valid until {prof['valid_until']})")
        print(f"run the rig with: hil launch SCENARIO --set rig.secure={d}")
        print(f"tune with:        hil param set --set rig.secure={d} --credentials "
              f"{d}/{prof['tuner']}.credentials controller K_y=0.3")
        print(f"watch with:       hil status --set rig.secure={d} --credentials "
              f"{d}/{prof['read_only'][0]}.credentials")
        return 0

    p.set_defaults(func=run)
    return p
