import numpy as np

from egopressure.init.boxes import KeyingParams, box_of_mask, keying_mask
from egopressure.rig.camera import CameraCalibration, Intrinsics, look_at, rt_to_matrix


def _camera():
    intr = Intrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)
    R, T = look_at(np.array([0.0, 0.0, -0.5]), np.zeros(3), up=np.array([0.0, -1.0, 0.0]))
    return CameraCalibration("1", intr, intr, np.eye(4), rt_to_matrix(R, T))


def test_keying_keeps_skin_above_the_pad_only():
    cam = _camera()
    img = np.zeros((80, 100, 3), np.uint8)
    img[:] = (40, 160, 40)  # surround green (BGR)
    img[20:50, 30:60] = (90, 120, 200)  # skin
    img[50:70, 30:60] = (20, 20, 20)  # black stocking
    img[5:15, 5:15] = (230, 230, 230)  # white pad texture
    depth = np.full((80, 100), 500, np.uint16)  # the pad plane, mm (camera 0.5 m above; depth = colour sensor)
    depth[20:70, 30:60] = 450  # hand and sleeve 5 cm above the pad
    m = keying_mask(img, depth, cam, KeyingParams(grow_px=0))
    assert m[20:50, 30:60].all()
    assert not m[50:70].any() and not m[5:15, 5:15].any() and not m[:, :25].any()
    box = box_of_mask(m)
    np.testing.assert_allclose(box, [29.5, 19.5, 59.5, 49.5])


def test_no_hand_gives_no_box():
    assert box_of_mask(np.zeros((10, 10), bool)) is None
    m = np.zeros((10, 10), bool)
    m[2, 2] = True
    assert box_of_mask(m, min_area_px=5) is None
