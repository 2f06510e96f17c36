"""Raw sessions recorded as k4arecorder MKVs (docs/raw-session.md, "MKV
layout"), and the pad log checks shared by both layouts: every error names the
culprit."""

import json
import shutil

import numpy as np
import pytest

from egopressure.io.k4a import K4aDeviceConfig
from egopressure.io.raw import MarkerLog, RawSessionError, SequenceMeta, read_raw_session
from egopressure.io.raw_writer import RawSessionWriter, RecordingDevice
from egopressure.rig.camera import CAMERA_TOKENS, CameraCalibration, Intrinsics, RigCalibration, look_at, rt_to_matrix
from egopressure.rig.timing import RigTiming
from egopressure.synth.mkv import synthetic_devices

SEQS = ("p_001_calibration_routine_right", "p_001_press_palm_low_right")
SEQ = SEQS[1]


def tiny_mkv_calibration() -> RigCalibration:
    """Colour 64 x 36 (the 1440P / 1080P modes down-scaled), depth 40 x 36 (NFOV unbinned / 16)."""
    cams = {}
    for i, t in enumerate(CAMERA_TOKENS):
        color = Intrinsics(60.0 + i, 60.5, 31.7, 17.2, 64, 36, np.array([0.01, -0.002, 1e-4, -2e-4, 0, 0, 0, 0]))
        depth = Intrinsics(31.0, 31.2, 19.6, 17.4, 40, 36, np.array([0.2, 0.01, 0, 0, 0, 0.1, 0, 0]))
        R, T = look_at(np.array([0.5 * np.cos(i), 0.5 * np.sin(i), -0.4]), np.zeros(3))
        d2c = rt_to_matrix(np.eye(3), np.array([-0.032, -0.002, 0.004]))
        cams[t] = CameraCalibration(t, color, depth, d2c, None if t == "d" else rt_to_matrix(R, T), f"SN{i:04d}")
    return RigCalibration(cams)


def write_mkv_session(root, n_frames: int = 6, seed: int = 0, devices: dict | None = None):
    rng = np.random.default_rng(seed)
    calib, timing = tiny_mkv_calibration(), RigTiming()
    w = RawSessionWriter(root, "tiny-mkv", layout="mkv")
    w.write_rig(calib, {"markers": [{"id": str(i), "position": [0.1 * i, 0.0, 0.0]} for i in range(9)]}, timing,
                devices or synthetic_devices(calib, timing))
    period = timing.trigger_period_us
    for name in SEQS:
        gesture = name[len("p_001_"):-len("_right")]
        s = w.sequence(SequenceMeta(name, {"id": "p_001", "hand_side": "right"}, gesture, "right", 1,
                                    gesture == "calibration_routine"))
        origin = 1_700_000_000_000_000
        s.write_marker_log(MarkerLog(origin + 2 * period - 100, origin + (n_frames - 1) * period - 100, origin, period))
        for t in CAMERA_TOKENS:
            offset = int(rng.integers(0, 10**9))
            for k in range(1, n_frames):
                s.write_frame(t, offset + k * period, rng.integers(0, 255, (36, 64, 3), dtype=np.uint8),
                              rng.integers(300, 900, (36, 40), dtype=np.uint16),
                              rng.integers(0, 3000, (36, 40), dtype=np.uint16))
        m = n_frames * 4
        s.write_pressure(rng.random((m, 105, 185), dtype=np.float32), origin + 8000 + np.arange(m) * 8333)
        s.close()
    return w.finish()


@pytest.fixture
def mkv_session(tmp_path):
    return write_mkv_session(tmp_path / "mkv-session")


def test_reads_an_mkv_session(mkv_session):
    s = read_raw_session(mkv_session)
    assert s.layout == "mkv" and list(s.sequences) == list(SEQS)
    seq = s.sequences[SEQ]
    assert seq.layout == "mkv" and not seq.cameras and set(seq.recordings) == set(CAMERA_TOKENS)
    assert not (mkv_session / "rig" / "k4a").exists() and (mkv_session / SEQ / "cam-4.mkv").is_file()
    want = tiny_mkv_calibration()
    for t in CAMERA_TOKENS:
        got = s.calibration[t]
        for a, b in ((got.color, want[t].color), (got.depth, want[t].depth)):
            assert (a.width, a.height) == (b.width, b.height)
            np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(a.dist, b.dist)
        np.testing.assert_allclose(got.depth_to_color, want[t].depth_to_color, atol=1e-12)
        assert got.serial == want[t].serial and got.is_static == want[t].is_static
    # exposure delays from the wired-sync tags: d the MASTER (0), statics SUBORDINATE by 160 µs steps
    assert s.timing.exposure_delay_us == RigTiming().exposure_delay_us
    assert seq.recordings["d"].device.wired_sync_mode == "MASTER"
    assert seq.recordings["3"].device.subordinate_delay_us == 480
    caps = list(seq.recordings["2"].captures())
    assert len(caps) == 5 and caps[0].depth.shape == (36, 40)


def test_sequence_key_follows_the_recordings(mkv_session):
    k = read_raw_session(mkv_session).sequence_key(SEQ)
    f = mkv_session / SEQ / "cam-2.mkv"
    data = bytearray(f.read_bytes())
    data[-2000] ^= 0xFF
    f.write_bytes(bytes(data))
    assert read_raw_session(mkv_session).sequence_key(SEQ) != k


def test_complete_lists_every_recording(mkv_session):
    listing = json.loads((mkv_session / "COMPLETE").read_text())["recordings"]
    assert sorted(listing) == sorted(f"{s}/cam-{t}.mkv" for s in SEQS for t in CAMERA_TOKENS)
    assert listing[f"{SEQ}/cam-1.mkv"] == (mkv_session / SEQ / "cam-1.mkv").stat().st_size


def test_truncated_recording(mkv_session):
    f = mkv_session / SEQ / "cam-5.mkv"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(RawSessionError, match=rf"{f}: truncated: the file has \d+ bytes, its Matroska segment"):
        read_raw_session(mkv_session)


def test_recording_size_differs_from_complete(mkv_session):
    f = mkv_session / SEQ / "cam-5.mkv"
    with open(f, "ab") as h:
        h.write(b"\0" * 10)  # still a whole Matroska segment, but not the file the rig wrote
    with pytest.raises(RawSessionError, match=rf"{f}: \d+ bytes, but .*COMPLETE lists \d+: truncated or still being"):
        read_raw_session(mkv_session)


def test_missing_and_stray_recordings(mkv_session):
    (mkv_session / SEQ / "cam-6.mkv").rename(mkv_session / SEQ / "cam-8.mkv")
    with pytest.raises(RawSessionError, match=r"cam-8.mkv: not a camera of the rig"):
        read_raw_session(mkv_session)
    (mkv_session / SEQ / "cam-8.mkv").unlink()
    with pytest.raises(RawSessionError, match=rf"cam-6.mkv: recording of camera '6' is missing from sequence '{SEQ}'"):
        read_raw_session(mkv_session)


def test_standalone_camera_is_not_on_the_trigger(tmp_path):
    calib, timing = tiny_mkv_calibration(), RigTiming()
    devices = synthetic_devices(calib, timing)
    c = devices["4"].config
    devices["4"] = RecordingDevice(K4aDeviceConfig(c.color_mode, c.depth_mode, "STANDALONE", 0, 0, c.serial),
                                   devices["4"].calibration_json)
    root = write_mkv_session(tmp_path / "s", devices=devices)
    with pytest.raises(RawSessionError, match=r"cam-4.mkv: K4A_WIRED_SYNC_MODE is STANDALONE: the camera is not on"):
        read_raw_session(root)


def test_depth_delay_must_agree_with_rig_json(tmp_path):
    calib, timing = tiny_mkv_calibration(), RigTiming()
    devices = synthetic_devices(calib, timing)
    c = devices["2"].config
    devices["2"] = RecordingDevice(K4aDeviceConfig(c.color_mode, c.depth_mode, c.wired_sync_mode,
                                                   c.subordinate_delay_us, 250, c.serial), devices["2"].calibration_json)
    root = write_mkv_session(tmp_path / "s", devices=devices)
    with pytest.raises(RawSessionError, match=r"rig.json: exposure_delay_us\['2'\] is 320, but .*cam-2.mkv records "
                                              r"wired-sync mode SUBORDINATE \(subordinate delay 320 µs\) and depth "
                                              r"delay 250 µs: its IR exposes 570 µs"):
        read_raw_session(root)
    # without the field rig.json defers to the recordings: the sync stage sees the IR exposure
    rig = root / "rig" / "rig.json"
    d = json.loads(rig.read_text())
    del d["exposure_delay_us"]
    rig.write_text(json.dumps(d))
    assert read_raw_session(root).timing.exposure_delay_us["2"] == 570


def test_serial_must_match_the_rig_calibration(mkv_session):
    p = mkv_session / "rig" / "calibration.json"
    d = json.loads(p.read_text())
    d["camera_calibrations"]["7"]["SerialNo"] = "SN9999"
    p.write_text(json.dumps(d))
    with pytest.raises(RawSessionError, match=r"cam-7.mkv: recorded by device 'SN0007', but .*calibration.json gives "
                                              r"camera '7' SerialNo 'SN9999'"):
        read_raw_session(mkv_session)


def test_intrinsics_belong_in_the_recordings(mkv_session):
    p = mkv_session / "rig" / "calibration.json"
    d = json.loads(p.read_text())
    d["camera_calibrations"]["3"]["fx"] = 100.0
    p.write_text(json.dumps(d))
    with pytest.raises(RawSessionError, match=r"calibration.json: camera '3' holds 'fx': in an MKV session"):
        read_raw_session(mkv_session)


def test_one_device_per_camera_across_sequences(mkv_session):
    shutil.copy(mkv_session / SEQ / "cam-1.mkv", mkv_session / SEQS[0] / "cam-2.mkv")
    with pytest.raises(RawSessionError, match=r"cam-2.mkv: device settings or factory calibration differ"):
        read_raw_session(mkv_session, require_complete=False)


def test_unknown_layout(mkv_session):
    p = mkv_session / "session.json"
    p.write_text(p.read_text().replace('"mkv"', '"avi"'))
    with pytest.raises(RawSessionError, match=r"session.json: layout must be one of \('frames', 'mkv'\), got 'avi'"):
        read_raw_session(mkv_session)


# -- the pad log (both layouts) -------------------------------------------------------------


@pytest.mark.parametrize("layout", ["frames", "mkv"])
@pytest.mark.parametrize("shape", [(24, 104, 185), (24, 185, 105), (24, 105 * 185)])
def test_pad_grid_must_be_105_by_185(request, layout, shape):
    root = request.getfixturevalue("tiny_session" if layout == "frames" else "mkv_session")
    f = root / SEQ / "pressure" / "force.npy"
    np.save(f, np.zeros(shape, np.float32))
    with pytest.raises(RawSessionError, match=rf"{f}: pad grid must be \(N, 105, 185\), got "
                                              rf"\({', '.join(map(str, shape))}\)"):
        read_raw_session(root)


@pytest.mark.parametrize("layout", ["frames", "mkv"])
def test_pad_timestamps_running_backwards(request, layout):
    root = request.getfixturevalue("tiny_session" if layout == "frames" else "mkv_session")
    table = root / SEQ / "pressure" / "timestamps.csv"
    lines = table.read_text().splitlines()
    a = int(lines[5].split(",")[1])
    lines[6] = f"5,{a - 1000}"
    table.write_text("\n".join(lines) + "\n")
    with pytest.raises(RawSessionError, match=rf"{table}: os_timestamp_us not strictly increasing at frame 5 "
                                              rf"\({a} -> {a - 1000}: runs backwards\)"):
        read_raw_session(root)


def test_pad_log_writer_refuses_backwards_time(tmp_path):
    w = RawSessionWriter(tmp_path / "s", "x")
    s = w.sequence(SequenceMeta("p_001_x_right", {"id": "p_001"}, "x", "right"))
    with pytest.raises(ValueError, match="os_timestamp_us must be strictly increasing"):
        s.write_pressure(np.zeros((3, 105, 185), np.float32), [10, 30, 20])
