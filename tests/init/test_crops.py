import numpy as np
import pytest

from egopressure.init.crops import CropWindow, imagenet_tensor, resize_crop


def test_window_is_centred_and_round_trips():
    w = CropWindow.around_box(np.array([99.5, 49.5, 199.5, 129.5]), 1.3)
    assert w.side == 130
    np.testing.assert_allclose(w.center, [149.5, 89.5], atol=0.5)
    uv = np.array([[120.0, 70.0], [w.x0, w.y0]])
    np.testing.assert_allclose(w.from_norm(w.to_norm(uv)), uv)
    np.testing.assert_allclose(w.to_norm([[w.x0 - 0.5, w.y0 - 0.5]]), [[-0.5, -0.5]])


def test_extract_and_paste_are_inverse_with_border():
    img = np.arange(20 * 30, dtype=np.int32).reshape(20, 30)
    w = CropWindow(-3, 5, 10)
    crop = w.extract(img)
    assert crop.shape == (10, 10)
    np.testing.assert_array_equal(crop[:, 3:], img[5:15, 0:7])
    np.testing.assert_array_equal(crop[:, 0], img[5:15, 0])  # replicated border
    back = w.paste(crop, img.shape, fill=-1)
    np.testing.assert_array_equal(back[5:15, 0:7], img[5:15, 0:7])
    assert (back[:5] == -1).all()


def test_bad_boxes_are_refused():
    with pytest.raises(ValueError, match="box"):
        CropWindow.around_box(np.array([10.0, 10.0, 5.0, 20.0]), 1.3)
    with pytest.raises(ValueError, match="overlap"):
        CropWindow(100, 100, 10).extract(np.zeros((20, 20, 3), np.uint8))


def test_resize_flip_and_normalise():
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, :10] = 255
    r = resize_crop(img, 20, flip=True)
    assert r.shape == (20, 20, 3) and r[:, -1].min() == 255 and r[:, 0].max() == 0
    x = imagenet_tensor(np.full((4, 4, 3), 255, np.uint8))
    assert x.shape == (1, 3, 4, 4)
    np.testing.assert_allclose(x[0, :, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]),
                               rtol=1e-6)
