"""Validation of the raw-session layout: every error names the culprit."""

import json
import shutil

import numpy as np
import pytest

from egopressure.io.raw import RawSessionError, read_raw_session

SEQ = "p_001_press_palm_low_right"


def test_reads_a_valid_session(tiny_session):
    s = read_raw_session(tiny_session)
    assert list(s.sequences) == ["p_001_calibration_routine_right", SEQ]
    seq = s.sequences[SEQ]
    assert seq.meta.participant_id == "p_001" and seq.meta.hand_side == "right"
    assert s.sequences["p_001_calibration_routine_right"].meta.is_calibration
    assert seq.cameras["d"].n_frames == 5  # one start frame dropped
    assert seq.load_force().shape[1:] == (105, 185)
    assert s.calibration["3"].is_static and not s.calibration["d"].is_static


def test_sequence_key_follows_content_not_mtime(tiny_session):
    s = read_raw_session(tiny_session)
    k = s.sequence_key(SEQ)
    f = tiny_session / SEQ / "cam-2" / "frames.csv"
    f.touch()
    assert read_raw_session(tiny_session).sequence_key(SEQ) == k
    f.write_text(f.read_text().replace(",", ",1", 1).replace(",1", ",", 1) + "\n")
    ir = tiny_session / SEQ / "cam-2" / "ir" / "000001.png"
    data = bytearray(ir.read_bytes())
    data[-20] ^= 0xFF
    ir.write_bytes(bytes(data))
    assert read_raw_session(tiny_session).sequence_key(SEQ) != k


def test_incomplete_session_refused(tiny_session):
    (tiny_session / "COMPLETE").unlink()
    with pytest.raises(RawSessionError, match="COMPLETE: completion marker missing"):
        read_raw_session(tiny_session)


def test_missing_camera(tiny_session):
    shutil.rmtree(tiny_session / SEQ / "cam-5")
    with pytest.raises(RawSessionError, match=r"cam-5: camera '5' is missing"):
        read_raw_session(tiny_session)


def test_timestamp_table_does_not_match_files(tiny_session):
    (tiny_session / SEQ / "cam-3" / "color" / "000002.jpg").unlink()
    with pytest.raises(RawSessionError, match=r"cam-3/color: 1 frame file\(s\) listed in frames.csv are missing, first 000002.jpg"):
        read_raw_session(tiny_session)


def test_extra_file_not_in_table(tiny_session):
    shutil.copy(tiny_session / SEQ / "cam-3" / "ir" / "000001.png", tiny_session / SEQ / "cam-3" / "ir" / "000099.png")
    with pytest.raises(RawSessionError, match=r"cam-3/ir: 1 file\(s\) not listed in frames.csv, first 000099.png"):
        read_raw_session(tiny_session)


def test_non_monotonic_timestamps(tiny_session):
    table = tiny_session / SEQ / "cam-4" / "frames.csv"
    lines = table.read_text().splitlines()
    f2, t2 = lines[3].split(",")
    lines[3] = f"{f2},{int(lines[2].split(',')[1]) - 5}"
    table.write_text("\n".join(lines) + "\n")
    with pytest.raises(RawSessionError, match=r"cam-4/frames.csv: device_timestamp_us not strictly increasing at frame 2"):
        read_raw_session(tiny_session)


def test_wrong_pad_grid_shape(tiny_session):
    np.save(tiny_session / SEQ / "pressure" / "force.npy", np.zeros((24, 104, 185), np.float32))
    with pytest.raises(RawSessionError, match=r"force.npy: pad grid must be \(N, 105, 185\), got \(24, 104, 185\)"):
        read_raw_session(tiny_session)


def test_pad_rows_disagree_with_timestamps(tiny_session):
    np.save(tiny_session / SEQ / "pressure" / "force.npy", np.zeros((5, 105, 185), np.float32))
    with pytest.raises(RawSessionError, match=r"force.npy: 5 pad frames but timestamps.csv has 24 rows"):
        read_raw_session(tiny_session)


def test_bad_calibration_field(tiny_session):
    p = tiny_session / "rig" / "calibration.json"
    d = json.loads(p.read_text())
    del d["camera_calibrations"]["4"]["ModelViewMatrix"]
    p.write_text(json.dumps(d))
    with pytest.raises(RawSessionError, match=r"calibration.json: static camera '4': calibration field 'ModelViewMatrix' is missing"):
        read_raw_session(tiny_session)


def test_bad_json(tiny_session):
    (tiny_session / SEQ / "marker_log.json").write_text("{not json")
    with pytest.raises(RawSessionError, match=r"marker_log.json: not valid JSON"):
        read_raw_session(tiny_session)
