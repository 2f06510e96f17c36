"""Ingest of an MKV session: the same store as the frame-folder session of the
same recording, and errors that name the file and leave nothing half-ingested."""

import json
import shutil

import h5py
import numpy as np
import pytest

from egopressure.io.ingest import IngestConfig, IngestedSequence
from egopressure.io.k4a import K4aRecording
from egopressure.io.raw import RawSessionError, read_raw_session
from egopressure.io.store import Workspace
from egopressure.stages.ingest import raw_ref, run_ingest

SEQ = "p_001_index_press_high_right"


@pytest.fixture(scope="module")
def sim_mkv_dir(tmp_path_factory):
    """The tiny simulated session (the seed of `sim_session_dir`) in the MKV layout."""
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    out = tmp_path_factory.mktemp("sim-mkv") / "session"
    simulate_session(out, sim_preset("tiny"), layout="mkv")
    return out


def _ingest(session_dir, ws_dir, seq=SEQ, **cfg):
    s = read_raw_session(session_dir)
    store = Workspace(ws_dir).sequence(f"{s.session_id}/{seq}")
    return run_ingest(store, raw_ref(s, seq), IngestConfig(**cfg), s), store


def _datasets(g: h5py.Group, prefix=""):
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            yield from _datasets(v, f"{prefix}{k}/")
        else:
            yield f"{prefix}{k}", v


def test_mkv_and_frame_folders_give_the_same_store(sim_session_dir, sim_mkv_dir, tmp_path):
    a, sa = _ingest(sim_session_dir, tmp_path / "ws-frames")
    b, sb = _ingest(sim_mkv_dir, tmp_path / "ws-mkv")
    assert b.computed and all(b.metrics[f"incomplete_captures_{t}"] == 0 for t in "d1234567")
    with IngestedSequence.open(sa) as x, IngestedSequence.open(sb) as y:
        names = dict(_datasets(x.h5))
        assert set(names) == set(dict(_datasets(y.h5)))
        for name, ds in names.items():
            other = y.h5[name]
            if ds.dtype.kind == "O":  # colour: the JPEG bytes, carried over unchanged
                assert all(np.array_equal(ds[i], other[i]) for i in range(len(ds))), name
            else:
                assert ds.dtype == other.dtype and np.array_equal(ds[()], other[()]), name
        for t in "d1234567":
            assert dict(x.h5[f"cameras/{t}"].attrs).keys() == dict(y.h5[f"cameras/{t}"].attrs).keys()
            for k, v in x.h5[f"cameras/{t}"].attrs.items():
                np.testing.assert_array_equal(v, y.h5[f"cameras/{t}"].attrs[k])
        assert x.timing == y.timing and x.marker_log == y.marker_log and x.meta == y.meta
        for t in "d1234567":
            for p, q in ((x.calibration[t].color, y.calibration[t].color), (x.calibration[t].depth, y.calibration[t].depth)):
                assert (p.width, p.height) == (q.width, q.height)
                np.testing.assert_allclose([p.fx, p.fy, p.cx, p.cy], [q.fx, q.fy, q.cx, q.cy], rtol=0, atol=1e-9)
                np.testing.assert_array_equal(p.dist, q.dist)
            np.testing.assert_allclose(x.calibration[t].depth_to_color, y.calibration[t].depth_to_color, atol=1e-12)
        rec = json.loads(y.h5.attrs["recordings_json"])
        assert rec["3"]["file"] == "cam-3.mkv" and rec["3"]["device"]["wired_sync_mode"] == "SUBORDINATE"
    # cached like any ingest: same content, same key
    again, _ = _ingest(sim_mkv_dir, tmp_path / "ws-mkv")
    assert not again.computed and again.key == b.key


def _corrupt_colour(mkv, capture: int) -> None:
    """Drop the end-of-image marker of one MJPG frame inside `mkv` (the container stays whole)."""
    jpg = list(K4aRecording(mkv).captures())[capture].color_jpeg
    data = mkv.read_bytes()
    assert data.count(jpg) == 1
    i = data.index(jpg) + len(jpg) - 2
    mkv.write_bytes(data[:i] + b"\xff\x00" + data[i + 2:])


def test_corrupt_colour_frame_names_file_and_capture(sim_mkv_dir, tmp_path):
    session = tmp_path / "s"
    shutil.copytree(sim_mkv_dir, session)
    mkv = session / SEQ / "cam-7.mkv"  # the last camera: the others are read first
    _corrupt_colour(mkv, 4)
    with pytest.raises(RawSessionError, match=rf"{mkv}: track COLOR, capture 4: unreadable or truncated colour"):
        _ingest(session, tmp_path / "ws", workers=1)
    s = read_raw_session(session)
    store = Workspace(tmp_path / "ws").sequence(f"{s.session_id}/{SEQ}")
    assert not store.has("ingest") and not list(store.dir.glob("ingest.h5*"))


def test_truncated_recording_fails_before_ingest(sim_mkv_dir, tmp_path):
    session = tmp_path / "s"
    shutil.copytree(sim_mkv_dir, session)
    mkv = session / SEQ / "cam-2.mkv"
    mkv.write_bytes(mkv.read_bytes()[: mkv.stat().st_size // 2])
    with pytest.raises(RawSessionError, match=rf"{mkv}: truncated"):
        _ingest(session, tmp_path / "ws")
    assert not (tmp_path / "ws").exists() or not list((tmp_path / "ws").rglob("ingest.h5*"))


def test_uncompressed_store_option(sim_mkv_dir, tmp_path):
    res, store = _ingest(sim_mkv_dir, tmp_path / "ws", compression="none")
    with IngestedSequence.open(store) as ing:
        assert ing.h5["cameras/1/depth"].compression is None and ing.h5["cameras/1/depth"].chunks[0] == 1
        rec = K4aRecording(sim_mkv_dir / SEQ / "cam-1.mkv")
        np.testing.assert_array_equal(ing.depth("1", 3), list(rec.captures())[3].depth)
