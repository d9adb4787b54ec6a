import shutil

import pytest

from hil.rig.recorder import McapRecorder, read_mcap


def test_mcap_readable_after_a_crash(tmp_path):
    """A chunk closes (and reaches the file) once it is CHUNK_S old: a crash loses at most
    the last CHUNK_S of the recording."""
    from hil.rig.recorder import CHUNK_S

    now = [0.0]
    r = McapRecorder(tmp_path / "run.mcap", clock=lambda: now[0])
    for i in range(3000):  # 10 messages a second of the recorder's clock
        now[0] = 0.1 * i
        r.write("hil/auv1/plant/clock", "clock", {"k": i, "t": 0.1 * i, "dt": 0.1, "stop": False},
                i * 100_000_000)
    r.write_can(0x100, bytes(8), 1)
    shutil.copy(tmp_path / "run.mcap", tmp_path / "crashed.mcap")  # no footer, like a kill -9
    r.close()
    full = list(read_mcap(tmp_path / "run.mcap"))
    assert len(full) == 3001 and full[-1][2]["name"] == "ESC_Command"
    cut = list(read_mcap(tmp_path / "crashed.mcap"))
    ks = [m["k"] for topic, _, m in cut if topic.endswith("clock")]
    # everything but the chunk still open: at most CHUNK_S (10 messages a second) lost
    assert ks == list(range(len(ks))) and len(ks) >= 3000 - 10 * CHUNK_S - 1
    assert cut[0][2] == {"k": 0, "t": 0.0, "dt": 0.1, "stop": False}
    # one chunk a CHUNK_S, not one per 32 KiB: what a long run holds in memory until its end
    from mcap.reader import make_reader

    with open(tmp_path / "run.mcap", "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.chunk_count == pytest.approx(300 / CHUNK_S, abs=2)


def test_extended_id_frames_are_not_read_as_dbc_frames(tmp_path):
    """A VESC SET_RPM to controller 0 has the extended id 0x300, the DBC heartbeat's number."""
    r = McapRecorder(tmp_path / "run.mcap")
    r.write_can(0x300, bytes(8), 1)
    r.write_can(0x300, bytes.fromhex("00000bb8"), 2, is_extended_id=True)
    r.close()
    (_, _, std), (_, _, ext) = list(read_mcap(tmp_path / "run.mcap"))
    assert std["name"] == "Driver_Heartbeat" and not std["extended"]
    assert ext["name"] is None and ext["extended"] and ext["data"] == "00000bb8"


def test_nan_and_inf_are_recorded_as_null(tmp_path):
    r = McapRecorder(tmp_path / "run.mcap")
    r.write("hil/auv1/plant/clock", "clock", {"k": 1, "t": 0.1, "dt": 0.1, "stop": False}, 1)
    r.write("hil/auv1/driver/diag", "diag",
            {"t": 0.1, "node": "driver", "state": "x", "counters": {"a": 1.0},
             "stats": {"nan": float("nan"), "inf": float("inf")}}, 2)
    r.close()
    (_, _, clock), (_, _, diag) = list(read_mcap(tmp_path / "run.mcap"))
    assert clock == {"k": 1, "t": 0.1, "dt": 0.1, "stop": False}
    assert diag["stats"] == {"nan": None, "inf": None} and diag["counters"] == {"a": 1.0}
