import cv2
import numpy as np

from egopressure.init.boxes import KeyingParams, keying_colour
from egopressure.init.mask_refine import grabcut_refine


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _scene(seed: int = 0):
    """A light-wood-like pad (tan stripes with noise), a skin-coloured hand
    blob on it, and its depth support (the blob grown by 2 px, as the coarser
    depth sensor gives)."""
    rng = np.random.default_rng(seed)
    H, W = 120, 160
    yy, xx = np.mgrid[0:H, 0:W]
    stripes = 0.5 + 0.5 * np.sin(xx / 4.0 + 3 * np.sin(yy / 17.0))
    wood = np.stack([120 + 40 * stripes, 165 + 35 * stripes, 200 + 30 * stripes], -1)  # BGR tan
    img = wood + rng.normal(0, 4, (H, W, 3))
    hand = np.zeros((H, W), np.uint8)
    cv2.ellipse(hand, (80, 60), (34, 20), 20, 0, 360, 1, -1)
    cv2.rectangle(hand, (95, 30), (104, 52), 1, -1)  # a raised finger
    hand = hand > 0
    img[hand] = np.array([120, 150, 215]) + rng.normal(0, 4, (int(hand.sum()), 3))  # skin, BGR
    img = np.clip(img, 0, 255).astype(np.uint8)
    support = cv2.dilate(hand.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return img, hand, support


def _soft_segmenter_mask(hand: np.ndarray) -> np.ndarray:
    """What the small segmenter gives: the finger cut off and a spill on one side."""
    m = hand.copy()
    m[30:45, 95:105] = False
    spill = np.zeros_like(m)
    cv2.ellipse(spill.view(np.uint8), (70, 78), (22, 6), 20, 0, 360, 1, -1)
    return m | spill


def test_grabcut_recovers_the_cut_finger_and_drops_the_spill():
    img, hand, support = _scene()
    seg = _soft_segmenter_mask(hand)
    ok = keying_colour(img, KeyingParams())
    before = _iou(seg & support, hand)
    out = grabcut_refine(img, seg, support, ok, sure_erode_px=3, iterations=2)
    after = _iou(out, hand)
    assert before < 0.9
    assert after > 0.97 and after > before + 0.05, (before, after)
    assert not (out & ~support).any()


def test_grabcut_is_deterministic_and_keeps_out_the_keyed_colours():
    img, hand, support = _scene(1)
    seg = _soft_segmenter_mask(hand)
    ok = keying_colour(img, KeyingParams())
    ok[:, :70] = False  # e.g. the surround green or the stocking on the left
    cv2.randu(np.empty((4, 4), np.uint8), 0, 255)  # move OpenCV's generator
    a = grabcut_refine(img, seg, support, ok)
    b = grabcut_refine(img, seg, support, ok)
    np.testing.assert_array_equal(a, b)
    assert not a[:, :70].any() and a[:, 70:].any()


def test_nothing_to_cut_returns_the_mask():
    img, hand, support = _scene()
    ok = np.ones(hand.shape, bool)
    empty = np.zeros_like(hand)
    assert grabcut_refine(img, empty, support, ok) is empty
    # The mask already fills the support: no candidate background pixel.
    assert grabcut_refine(img, support, support, ok) is support


def test_grabcut_keeps_thin_fingers_tinted_by_the_surround():
    """A real view-frame of the simulator (demo palm press, the far static
    view 7, frame 30; tests/init/data/palm_press_view7.npz: the colour crop,
    the segmenter's mask, the depth support and the ground-truth mask). The
    fingers reach over the surround green, whose bounce tints them; with a
    3 px sure-hand erosion nothing of them was sure hand and GrabCut dropped
    them (IoU 0.77). The default keeps them."""
    from pathlib import Path

    c = np.load(Path(__file__).parent / "data" / "palm_press_view7.npz")
    ok = keying_colour(c["bgr"], KeyingParams())
    seg = c["segmenter"] & c["support"]
    out = grabcut_refine(c["bgr"], seg, c["support"], ok)
    gt = c["groundtruth"]
    assert _iou(out, gt) > 0.9, _iou(out, gt)
    assert (out & gt).sum() > 0.9 * gt.sum()
