"""The simulated rig as Azure Kinects (egopressure.synth.mkv): modes, wired
sync, factory-style calibrations that the SDK's rules turn back into the
simulated cameras; and `egopressure synth --format`."""

import cv2
import numpy as np
import pytest

from egopressure.io.k4a import K4aRecording
from egopressure.io.k4a_writer import K4aRecordingWriter
from egopressure.io.k4a_calibration import (
    COLOR_RESOLUTIONS, color_mode_intrinsics, depth_mode_intrinsics, depth_to_color,
    parse_factory_calibration,
)
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.timing import RigTiming
from egopressure.synth.mkv import synthetic_devices
from egopressure.synth.rig import make_rig_calibration


@pytest.mark.parametrize("color_scale,depth_scale", [(0.125, 0.25), (0.25, 0.5), (0.5, 1.0)])
def test_factory_calibrations_give_back_the_simulated_cameras(color_scale, depth_scale):
    calib, timing = make_rig_calibration(3, color_scale, depth_scale), RigTiming()
    devices = synthetic_devices(calib, timing)
    for t in CAMERA_TOKENS:
        dev, cam = devices[t], calib[t]
        assert dev.config.color_mode == ("MJPG_1080P" if t == "d" else "MJPG_1440P")
        assert dev.config.depth_mode == "NFOV_UNBINNED" and dev.config.serial == cam.serial
        depth, color = parse_factory_calibration(dev.calibration_json)
        # factory style: full sensors, normalised, 0-cornered
        assert (depth.width, depth.height, color.width, color.height) == (1024, 1024, 4096, 3072)
        mode = COLOR_RESOLUTIONS[dev.config.color_mode.split("_")[1]]
        s = mode.output[0] / cam.color.width
        full_cx = (cam.color.cx + 0.5) * s - 0.5  # the simulated camera at the mode's full size
        assert color.cx == pytest.approx((full_cx + 0.5 + mode.crop[0]) / mode.binned[0], abs=1e-12)
        assert 0.4 < color.cx < 0.6 and 0.4 < depth.cy < 0.6 and 0.3 < color.fx < 0.7
        for got, want in ((color_mode_intrinsics(color, dev.config.color_mode), cam.color),
                          (depth_mode_intrinsics(depth, dev.config.depth_mode), cam.depth)):
            back = got.scaled(want.width / got.width)  # the track is the mode down-scaled
            assert (back.width, back.height) == (want.width, want.height)
            np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [want.fx, want.fy, want.cx, want.cy],
                                       rtol=0, atol=1e-9)
            np.testing.assert_array_equal(back.dist, want.dist)
        np.testing.assert_allclose(depth_to_color(depth, color), cam.depth_to_color, atol=1e-15)


def test_wired_sync_follows_the_rig_timing():
    timing = RigTiming()
    devices = synthetic_devices(make_rig_calibration(0), timing)
    assert devices["d"].config.wired_sync_mode == "MASTER" and devices["d"].config.ir_exposure_delay_us == 0
    for t in CAMERA_TOKENS[1:]:
        c = devices[t].config
        assert c.wired_sync_mode == "SUBORDINATE" and c.subordinate_delay_us == timing.exposure_delay_us[t]
        assert c.depth_delay_us == 0 and c.ir_exposure_delay_us == timing.exposure_delay_us[t]


def test_no_mode_for_an_odd_aspect():
    from dataclasses import replace

    from egopressure.rig.camera import RigCalibration

    cams = dict(make_rig_calibration(0).cameras)
    cams["2"] = replace(cams["2"], depth=replace(cams["2"].depth, width=100, height=100 * 4 // 3))
    with pytest.raises(ValueError, match=r"camera '2' depth: no Azure Kinect mode has the aspect of a 100 x 133 image"):
        synthetic_devices(RigCalibration(cams), RigTiming())


def test_recordings_are_byte_identical_for_the_same_input(tmp_path):
    calib = make_rig_calibration(1, 0.125, 0.25)
    dev = synthetic_devices(calib, RigTiming())["4"]
    rng = np.random.default_rng(0)
    jpg = cv2.imencode(".jpg", rng.integers(0, 255, (180, 320, 3), dtype=np.uint8))[1].tobytes()
    depth = rng.integers(0, 2000, (144, 160), dtype=np.uint16)
    out = []
    for name in ("a.mkv", "b.mkv"):
        with K4aRecordingWriter(tmp_path / name, dev.config, (320, 180), (160, 144), dev.calibration_json) as w:
            for k in range(3):
                w.write_capture(jpg, depth, depth, 7_000_000 + 33_333 * k)
        out.append((tmp_path / name).read_bytes())
    assert out[0] == out[1]
    r = K4aRecording(tmp_path / "a.mkv")
    np.testing.assert_allclose([r.color_intrinsics.cx, r.depth_intrinsics.fy], [calib["4"].color.cx, calib["4"].depth.fy])


def test_synth_cli_format_option(tmp_path):
    import typer
    from typer.testing import CliRunner

    from deployments.sim_commands import register

    app = typer.Typer()
    register(app)
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "s"), "--preset", "tiny", "--format", "avi"])
    assert r.exit_code == 2 and "--format must be frames or mkv" in r.output
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "s"), "--format", "mkv", "--preview"])
    assert r.exit_code == 2 and "--preview reads frame folders" in r.output
    assert not (tmp_path / "s").exists()
