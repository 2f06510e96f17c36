import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from egopressure.io.ingest import IngestConfig, IngestedSequence
from egopressure.io.raw import RawSessionError, read_raw_session
from egopressure.io.store import Workspace
from egopressure.stages.ingest import raw_ref, run_ingest

SEQ = "p_001_press_palm_low_right"


def _store(session_dir, ws_dir, seq=SEQ):
    """The sequence's slot in the workspace: store/<session>/<sequence>/."""
    return Workspace(ws_dir).sequence(f"{read_raw_session(session_dir).session_id}/{seq}")


def _ingest(session_dir, ws_dir, seq=SEQ):
    s = read_raw_session(session_dir)
    return run_ingest(_store(session_dir, ws_dir, seq), raw_ref(s, seq), IngestConfig(), s)


def test_ingest_stores_every_stream_unchanged(tiny_session, tmp_path):
    res = _ingest(tiny_session, tmp_path / "ws")
    assert res.computed and res.metrics["frames_d"] == 5
    s = read_raw_session(tiny_session)
    with IngestedSequence.open(Workspace(tmp_path / "ws").sequence(SEQ)) as ing:
        cam = s.sequences[SEQ].cameras["2"]
        for i in cam.frame:
            assert ing.color_jpeg("2", i) == cam.path("color", i).read_bytes()  # no re-encode
            np.testing.assert_array_equal(ing.depth("2", int(i)), cv2.imread(str(cam.path("depth", i)), -1))
            np.testing.assert_array_equal(ing.ir("2", int(i)), cv2.imread(str(cam.path("ir", i)), -1))
        np.testing.assert_array_equal(ing.device_timestamps("2"), cam.device_timestamp_us)
        np.testing.assert_array_equal(ing.force(), s.sequences[SEQ].load_force())
        assert ing.meta.gesture == "press_palm_low"
        assert ing.calibration["4"].to_release_json() == s.calibration["4"].to_release_json()
        assert ing.h5["cameras/2/depth"].chunks[0] == 1 and ing.h5["cameras/2/depth"].compression is None
    # same content -> same key, nothing recomputed
    again = _ingest(tiny_session, tmp_path / "ws")
    assert not again.computed and again.key == res.key


def test_dropped_frames_are_recorded_not_errors(tmp_path):
    from tiny_session import write_tiny_session

    session = write_tiny_session(tmp_path / "s", n_frames=8)
    table = session / SEQ / "cam-6" / "frames.csv"
    lines = table.read_text().splitlines()
    # make frame 3 arrive two periods after frame 2: one dropped exposure
    rows = [tuple(map(int, l.split(","))) for l in lines[1:]]
    rows = [(f, t + (33333 if f >= 3 else 0)) for f, t in rows]
    table.write_text("frame,device_timestamp_us\n" + "\n".join(f"{f},{t}" for f, t in rows) + "\n")
    res = _ingest(session, tmp_path / "ws")
    assert res.metrics["dropped_6"] == 1 and res.metrics["dropped_5"] == 0
    with IngestedSequence.open(Workspace(tmp_path / "ws").sequence(SEQ)) as ing:
        assert list(ing.h5["cameras/6"].attrs["dropped_before"]) == [3]


def test_truncated_jpeg_names_the_file(tiny_session, tmp_path):
    p = tiny_session / SEQ / "cam-1" / "color" / "000003.jpg"
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    with pytest.raises(RawSessionError, match=r"cam-1/color/000003.jpg: unreadable or truncated colour image"):
        _ingest(tiny_session, tmp_path / "ws")
    assert not _store(tiny_session, tmp_path / "ws").has("ingest")


def test_unreadable_depth_names_the_file(tiny_session, tmp_path):
    (tiny_session / SEQ / "cam-7" / "depth" / "000002.png").write_bytes(b"garbage")
    with pytest.raises(RawSessionError, match=r"cam-7/depth/000002.png: unreadable or truncated depth image"):
        _ingest(tiny_session, tmp_path / "ws")


def test_wrong_depth_dtype_names_the_file(tiny_session, tmp_path):
    cv2.imwrite(str(tiny_session / SEQ / "cam-7" / "ir" / "000002.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(RawSessionError, match=r"cam-7/ir/000002.png: ir frame must be uint16"):
        _ingest(tiny_session, tmp_path / "ws")


def test_colour_size_must_match_calibration(tiny_session, tmp_path):
    cv2.imwrite(str(tiny_session / SEQ / "cam-d" / "color" / "000001.jpg"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(RawSessionError, match=r"cam-d/color/000001.jpg: colour frame is 10x10, calibration says 64x36"):
        _ingest(tiny_session, tmp_path / "ws")


_KILL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from egopressure.io.ingest import IngestConfig
from egopressure.io.raw import read_raw_session
from egopressure.io.store import Workspace
from egopressure.stages.ingest import raw_ref, run_ingest
s = read_raw_session({session!r})
run_ingest(Workspace({ws!r}).sequence(s.session_id + "/" + {seq!r}), raw_ref(s, {seq!r}), IngestConfig(compression="gzip"), s)
"""


def test_killed_mid_write_leaves_nothing_trusted(tmp_path):
    """SIGKILL an ingest while it writes its temporary file: the old output
    stays intact, nothing partial is trusted, the next run succeeds."""
    from tiny_session import write_tiny_session
    import tiny_session as ts

    ts.COLOR_HW, ts.DEPTH_HW = (360, 640), (288, 320)  # big enough to take a while
    try:
        session = write_tiny_session(tmp_path / "s", sequences=(SEQ,), n_frames=40)
    finally:
        ts.COLOR_HW, ts.DEPTH_HW = (36, 64), (24, 32)
    ws = tmp_path / "ws"
    store = _store(session, ws)
    with store.publish("ingest", "an-older-key") as out:  # an earlier, different output
        out.h5["marker"] = np.arange(3)
    script = _KILL_SCRIPT.format(tests=os.path.dirname(__file__) + "/..", session=str(session), ws=str(ws), seq=SEQ)
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 60
    while time.time() < deadline and not list(store.dir.glob("ingest.h5.tmp-*")):
        time.sleep(0.002)
    assert list(store.dir.glob("ingest.h5.tmp-*")), "the ingest never started writing"
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert store.info("ingest").key == "an-older-key"       # the old output is untouched
    with store.open("ingest") as f:
        np.testing.assert_array_equal(f["marker"][()], np.arange(3))
    res = _ingest(session, ws)                               # next run: recomputes, no crash
    assert res.computed and store.info("ingest").key == res.key
    assert not list(store.dir.glob("*.tmp-*"))
