"""The k4arecorder reader and writer (egopressure.io.k4a) and the SDK's
calibration rules (egopressure.io.k4a_calibration), on a real Azure Kinect
recording (tests/io/data/azure_kinect/recording.mkv, pyk4a's test asset, MIT)
and on files written here."""

from pathlib import Path

import numpy as np
import pytest

from egopressure.io.k4a import CaptureStats, K4aDeviceConfig, K4aError, K4aRecording
from egopressure.io.k4a_writer import K4aRecordingWriter
from egopressure.io.k4a_calibration import (
    COLOR_RESOLUTIONS, DEPTH_MODES, K4aCalibrationError, color_mode_intrinsics, factory_calibration_json,
    parse_factory_calibration,
)
from egopressure.rig.camera import Intrinsics, project_points

FIXTURE = Path(__file__).parent / "data" / "azure_kinect" / "recording.mkv"


@pytest.fixture(scope="module")
def rec() -> K4aRecording:
    return K4aRecording(FIXTURE)


def _patched(tmp_path: Path, old: bytes, new: bytes) -> Path:
    """A copy of the fixture with one byte string replaced by another of the same length."""
    assert len(old) == len(new)
    data = FIXTURE.read_bytes()
    assert data.count(old) == 1, old
    out = tmp_path / "patched.mkv"
    out.write_bytes(data.replace(old, new))
    return out


# -- the real recording -------------------------------------------------------------------


def test_fixture_decodes(rec):
    caps = list(rec.captures())
    assert len(caps) == 1
    c = caps[0]
    assert c.color().shape == (720, 1280, 3)
    assert c.depth.shape == (576, 640) and c.depth.dtype == np.uint16
    assert c.ir.shape == (576, 640) and c.ir.dtype == np.uint16
    valid = c.depth[c.depth > 0]
    # An indoor scene 0.25-4 m away (NFOV unbinned), mm: big-endian read as little-endian would give
    # values like 0x1004 = 4100 -> 0x0410 = 1040 scrambled across the whole uint16 range.
    assert 0.3 < len(valid) / c.depth.size <= 1.0
    assert 250 < np.median(valid) < 4000 and valid.max() < 10_000
    # neighbouring depth pixels agree (a byte-swapped image would be noise)
    dx = np.abs(np.diff(c.depth.astype(np.int32), axis=1))
    both = (c.depth[:, 1:] > 0) & (c.depth[:, :-1] > 0)
    assert np.median(dx[both]) < 20
    assert c.ir.max() > 1000 and np.median(c.ir) < 2000
    assert c.color_jpeg[:2] == b"\xff\xd8" and c.color_jpeg.rstrip(b"\0").endswith(b"\xff\xd9")


def test_fixture_timestamps_and_tags(rec):
    # K4A_START_OFFSET_NS 336277000 (336277 µs); the capture's blocks sit at 463945 µs in the file
    # (pyk4a's RECORD_LENGTH for this asset), so its device time is 463945 + 336277 = 800222 µs.
    assert rec.start_offset_ns == 336_277_000
    c = next(rec.captures())
    assert c.color_timestamp_us == c.depth_timestamp_us == c.device_timestamp_us == 800_222
    assert rec.device == K4aDeviceConfig("MJPG_720P", "NFOV_UNBINNED", "STANDALONE", 0, 0, "001514394512")
    assert rec.device.ir_mode == "ACTIVE" and rec.device.ir_exposure_delay_us is None
    assert rec.tags["K4A_COLOR_FIRMWARE_VERSION"] == "1.6.110"
    assert rec.tracks["IR"].tags["K4A_IR_MODE"] == "ACTIVE"
    assert {t: (rec.tracks[t].width, rec.tracks[t].height) for t in rec.tracks} == {
        "COLOR": (1280, 720), "DEPTH": (640, 576), "IR": (640, 576)}


def test_fixture_depth_intrinsics_nfov_unbinned(rec):
    # calibration.json, depth camera (1024 x 1024): ModelParameters
    #   cx 0.51296979188919067, cy 0.51692354679107666, fx 0.4927808940410614, fy 0.49290284514427185,
    #   k1 0.54793977737426758, k2 -0.020971370860934258, k3 -0.0026522316038608551,
    #   k4 0.88967907428741455, k5 0.086130209267139435, k6 -0.013910384848713875, codx 0, cody 0,
    #   p2 -7.2104157879948616e-05, p1 2.0557534298859537e-05.
    # NFOV_UNBINNED: binned 1024 x 1024, crop (192, 180), image 640 x 576.
    #   cx' = 0.51296979188919067 * 1024 - 192 - 0.5 = 525.28106689453125 - 192.5 = 332.78106689453125
    #   cy' = 0.51692354679107666 * 1024 - 180 - 0.5 = 529.32971191406250 - 180.5 = 348.82971191406250
    #   fx' = 0.4927808940410614 * 1024 = 504.60763549804688
    #   fy' = 0.49290284514427185 * 1024 = 504.73251342773438
    d = rec.depth_intrinsics
    assert (d.width, d.height) == (640, 576)
    np.testing.assert_allclose([d.cx, d.cy, d.fx, d.fy],
                               [332.78106689453125, 348.8297119140625, 504.60763549804688, 504.73251342773438],
                               atol=1e-9)
    # OpenCV rational order (k1, k2, p1, p2, k3, k4, k5, k6): p1, p2 come from the end, swapped
    np.testing.assert_array_equal(d.dist, [0.54793977737426758, -0.020971370860934258, 2.0557534298859537e-05,
                                           -7.2104157879948616e-05, -0.0026522316038608551, 0.88967907428741455,
                                           0.086130209267139435, -0.013910384848713875])


def test_fixture_color_intrinsics_720p(rec):
    # calibration.json, colour camera (4096 x 3072, 4:3: no legacy conversion): ModelParameters
    #   cx 0.49984714388847351, cy 0.50661760568618774, fx 0.47796511650085449, fy 0.63742393255233765,
    #   k1 0.33012130856513977, k2 -2.4893965721130371, k3 1.453670859336853, k4 0.20891207456588745,
    #   k5 -2.302915096282959, k6 1.3751275539398193, codx 0, cody 0,
    #   p2 -0.00012944525224156678, p1 -0.00016178244550246745.
    # 720P: binned 1280 x 960, crop (0, 120), image 1280 x 720.
    #   cx' = 0.49984714388847351 * 1280 - 0 - 0.5 = 639.80434417724609 - 0.5 = 639.30434417724609
    #   cy' = 0.50661760568618774 * 960 - 120 - 0.5 = 486.35290145874023 - 120.5 = 365.85290145874023
    #   fx' = 0.47796511650085449 * 1280 = 611.79534912109375
    #   fy' = 0.63742393255233765 * 960 = 611.92697525024414
    c = rec.color_intrinsics
    assert (c.width, c.height) == (1280, 720)
    np.testing.assert_allclose([c.cx, c.cy, c.fx, c.fy],
                               [639.30434417724609, 365.85290145874023, 611.79534912109375, 611.92697525024414],
                               atol=1e-9)
    np.testing.assert_array_equal(c.dist, [0.33012130856513977, -2.4893965721130371, -0.00016178244550246745,
                                           -0.00012944525224156678, 1.453670859336853, 0.20891207456588745,
                                           -2.302915096282959, 1.3751275539398193])


def test_fixture_depth_to_color(rec):
    # Rt of the colour camera, relative to the depth camera (whose Rt is the identity): metres
    M = rec.depth_to_color
    np.testing.assert_allclose(M[:3, 3], [-0.032083429396152496, -0.0022053730208426714, 0.0038836926687508821])
    np.testing.assert_allclose(M[0, :3], [0.99999922513961792, 0.0011817576596513391, -0.00044814043212682009])
    np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-6)
    # the colour camera is tilted ~5-6 degrees about x against the depth camera (Azure Kinect)
    assert 4.5 < np.degrees(np.arccos(M[1, 1])) < 6.5


def test_fixture_depth_lands_in_the_colour_image(rec):
    """The calibration in use: back-project depth, move it to the colour camera,
    project: most valid depth pixels fall inside the colour image."""
    c = next(rec.captures())
    d = rec.depth_intrinsics
    v, u = np.nonzero(c.depth)
    z = c.depth[v, u] / 1000.0
    import cv2

    ideal = cv2.undistortPoints(np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2), d.K, d.dist).reshape(-1, 2)
    pts = np.column_stack([ideal * z[:, None], z])
    uv = project_points(pts, rec.depth_to_color[:3, :3], rec.depth_to_color[:3, 3], rec.color_intrinsics)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 720)
    assert inside.mean() > 0.6


# -- the SDK's rules, beyond the fixture's modes -------------------------------------------


def test_legacy_16_9_colour_calibration_is_made_4_3(rec):
    depth, color = parse_factory_calibration(rec.calibration_json)
    # The same camera stored at 16:9 (4096 x 2304): normalised x unchanged, y rescaled about the crop:
    # cy_43 = (cy_169 * 2304 + 384) / 3072, fy_43 = fy_169 * 2304 / 3072. So cy_169 = (cy_43 * 3072 - 384) / 2304.
    blob = {"CalibrationInformation": {"Cameras": [dict(c) for c in rec.calibration_json["CalibrationInformation"]["Cameras"]]}}
    cam = blob["CalibrationInformation"]["Cameras"][1]
    p = list(cam["Intrinsics"]["ModelParameters"])
    p[1] = (color.cy * 3072 - 384) / 2304
    p[3] = color.fy * 3072 / 2304
    cam["Intrinsics"] = {**cam["Intrinsics"], "ModelParameters": p}
    cam["SensorHeight"] = 2304
    _, legacy = parse_factory_calibration(blob)
    for mode in ("MJPG_720P", "MJPG_1536P", "MJPG_3072P"):
        a, b = color_mode_intrinsics(color, mode), color_mode_intrinsics(legacy, mode)
        np.testing.assert_allclose([a.cx, a.cy, a.fx, a.fy], [b.cx, b.cy, b.fx, b.fy], atol=1e-9)
    # 1536P: binned 2048 x 1536, no crop: cy' = cy * 1536 - 0.5
    assert color_mode_intrinsics(color, "MJPG_1536P").cy == pytest.approx(0.50661760568618774 * 1536 - 0.5)


def test_factory_calibration_round_trips_every_mode():
    rng = np.random.default_rng(3)
    for cmode, cinfo in COLOR_RESOLUTIONS.items():
        for dmode, dinfo in DEPTH_MODES.items():
            W, H = cinfo.output
            ci = Intrinsics(W * 0.48, W * 0.48, W / 2 + rng.uniform(-9, 9), H / 2 + rng.uniform(-9, 9), W, H,
                            rng.normal(0, 0.05, 8))
            w, h = dinfo.output
            di = Intrinsics(w * 0.8, w * 0.8, w / 2 + 3, h / 2 - 2, w, h, rng.normal(0, 0.05, 8))
            blob = factory_calibration_json(di, dmode, ci, f"MJPG_{cmode}", np.eye(4))
            d, c = parse_factory_calibration(blob)
            assert (c.width, c.height) == (4096, 3072) and (d.width, d.height) == (1024, 1024)
            assert 0 < c.cx < 1 and 0 < d.cy < 1  # normalised
            back = color_mode_intrinsics(c, f"MJPG_{cmode}")
            np.testing.assert_allclose([back.cx, back.cy, back.fx, back.fy], [ci.cx, ci.cy, ci.fx, ci.fy], atol=1e-9)
            np.testing.assert_array_equal(back.dist, ci.dist)


# -- writer ---------------------------------------------------------------------------------


def _write(path, rec, device, timestamps, drop=()):
    cap = next(rec.captures())
    with K4aRecordingWriter(path, device, (1280, 720), (640, 576), rec.calibration_json) as w:
        for k, ts in enumerate(timestamps):
            if k not in drop:
                w.write_capture(cap.color_jpeg, cap.depth, cap.ir, ts)
    return cap


def test_writer_round_trip_exact_microseconds(rec, tmp_path):
    dev = K4aDeviceConfig("MJPG_720P", "NFOV_UNBINNED", "SUBORDINATE", 480, 0, "SN7")
    ts = [5_000_000_123 + 33_333 * k + (k % 3) for k in range(5)]
    cap = _write(tmp_path / "a.mkv", rec, dev, ts)
    r = K4aRecording(tmp_path / "a.mkv")
    assert r.device == dev and r.device.ir_exposure_delay_us == 480
    assert r.start_offset_ns == ts[0] * 1000
    assert r.color_intrinsics == rec.color_intrinsics and r.depth_intrinsics == rec.depth_intrinsics
    got = list(r.captures())
    assert [c.device_timestamp_us for c in got] == ts
    assert all(c.color_jpeg == cap.color_jpeg for c in got)
    assert all(np.array_equal(c.depth, cap.depth) and np.array_equal(c.ir, cap.ir) for c in got)
    assert not (tmp_path / "a.mkv.part").exists()


@pytest.mark.parametrize("delay_us", [900, -700])
def test_depth_delay_pairs_colour_with_depth(rec, tmp_path, delay_us):
    """Depth exposes `delay_us` after colour: the captures still pair up, and
    the frame's device time is the depth/IR one."""
    dev = K4aDeviceConfig("MJPG_720P", "NFOV_UNBINNED", "MASTER", 0, delay_us)
    ts = [10_000_000 + 33_333 * k for k in range(4)]
    _write(tmp_path / "d.mkv", rec, dev, ts)
    r = K4aRecording(tmp_path / "d.mkv")
    assert r.device.depth_delay_us == delay_us and r.device.ir_exposure_delay_us == delay_us
    got = list(r.captures())
    assert [c.depth_timestamp_us for c in got] == ts
    assert [c.color_timestamp_us for c in got] == [t - delay_us for t in ts]


def test_incomplete_captures_are_counted_not_paired(rec, tmp_path):
    dev = K4aDeviceConfig("MJPG_720P", "NFOV_UNBINNED", "MASTER")
    path = tmp_path / "i.mkv"
    cap = next(rec.captures())
    ts = [1_000_000 + 33_333 * k for k in range(5)]
    with K4aRecordingWriter(path, dev, (1280, 720), (640, 576), rec.calibration_json) as w:
        for k, t in enumerate(ts):
            color = None if k == 1 else cap.color_jpeg  # the device lost this capture's colour image
            depth, ir = (None, None) if k == 3 else (cap.depth, cap.ir)  # ... and this one's depth and IR
            w.write_capture(color, depth, ir, t)
    stats = CaptureStats()
    got = list(K4aRecording(path).captures(stats))
    assert [c.device_timestamp_us for c in got] == [ts[0], ts[2], ts[4]]
    assert [c.index for c in got] == [0, 1, 2]
    assert stats.captures == 3 and stats.incomplete == {"COLOR": 1, "DEPTH": 1, "IR": 1}


# -- bad input: clear errors naming the file -------------------------------------------------


def test_truncated_recording(tmp_path):
    data = FIXTURE.read_bytes()
    for cut in (len(data) - 10, len(data) // 2, 4000):
        p = tmp_path / f"cut{cut}.mkv"
        p.write_bytes(data[:cut])
        with pytest.raises(K4aError, match=rf"{p}: (truncated|not a Matroska)"):
            K4aRecording(p)


def test_missing_track(tmp_path):
    p = _patched(tmp_path, b"\x53\x6e\x82IR", b"\x53\x6e\x82XR")  # the IR track's Name element
    with pytest.raises(K4aError, match=rf"{p}: track 'IR' is missing \(video tracks found: COLOR, DEPTH\)"):
        K4aRecording(p)


def test_unknown_modes(tmp_path):
    p = _patched(tmp_path, b"NFOV_UNBINNED", b"NFOV_UNBINNEX")
    with pytest.raises(K4aError, match=rf"{p}: tag K4A_DEPTH_MODE: unknown depth mode 'NFOV_UNBINNEX'"):
        K4aRecording(p)
    p = _patched(tmp_path, b"MJPG_720P", b"MJPG_999P")
    with pytest.raises(K4aError, match=rf"{p}: tag K4A_COLOR_MODE: unknown colour mode 'MJPG_999P'"):
        K4aRecording(p)
    p = _patched(tmp_path, b"STANDALONE", b"STANDALONX")
    with pytest.raises(K4aError, match=rf"{p}: tag K4A_WIRED_SYNC_MODE is 'STANDALONX'"):
        K4aRecording(p)


def test_colour_calibration_neither_16_9_nor_4_3(tmp_path):
    p = _patched(tmp_path, b'"SensorHeight":3072', b'"SensorHeight":3000')
    with pytest.raises(K4aError, match=rf"{p}: attachment 'calibration.json': colour camera: SensorWidth x "
                                       r"SensorHeight is 4096 x 3000, an aspect ratio that is neither 16:9 nor 4:3"):
        K4aRecording(p)


def test_depth_calibration_must_be_1024(tmp_path):
    p = _patched(tmp_path, b'"SensorHeight":1024', b'"SensorHeight":1000')
    with pytest.raises(K4aError, match=r"depth camera: SensorWidth x SensorHeight is 1024 x 1000, the SDK requires "
                                       r"1024 x 1024"):
        K4aRecording(p)


def test_track_size_must_be_the_mode_or_a_down_scale(rec, tmp_path):
    dev = K4aDeviceConfig("MJPG_720P", "NFOV_UNBINNED", "MASTER")
    p = tmp_path / "s.mkv"
    cap = next(rec.captures())
    with K4aRecordingWriter(p, dev, (1280, 720), (640, 570), rec.calibration_json) as w:
        w.write_capture(cap.color_jpeg, cap.depth[:570], cap.ir[:570], 1_000_000)
    with pytest.raises(K4aError, match=rf"{p}: track DEPTH is 640 x 570, but mode NFOV_UNBINNED records 640 x 576"):
        K4aRecording(p)


def test_calibration_errors_name_the_field():
    with pytest.raises(K4aCalibrationError, match="CalibrationInformation.Cameras"):
        parse_factory_calibration({})
    blob = factory_calibration_json(Intrinsics(500, 500, 320, 288, 640, 576), "NFOV_UNBINNED",
                                    Intrinsics(600, 600, 640, 360, 1280, 720), "MJPG_720P", np.eye(4))
    del blob["CalibrationInformation"]["Cameras"][1]["SensorWidth"]
    with pytest.raises(K4aCalibrationError, match="CALIBRATION_CameraPurposePhotoVideo: field 'SensorWidth'"):
        parse_factory_calibration(blob)
