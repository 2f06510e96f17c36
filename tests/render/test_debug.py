"""The golden-image debug flag: EGOPRESSURE_SAVE_RENDERS=<dir> writes renders."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from egopressure.render.debug import SAVE_RENDERS_ENV, save_debug_render, to_uint8


def test_nothing_is_written_without_the_variable(monkeypatch, tmp_path):
    monkeypatch.delenv(SAVE_RENDERS_ENV, raising=False)
    assert save_debug_render("x", torch.zeros(4, 4)) is None


def test_saves_png_when_set(monkeypatch, tmp_path):
    monkeypatch.setenv(SAVE_RENDERS_ENV, str(tmp_path / "renders"))
    views = torch.linspace(0, 1, 2 * 5 * 6).reshape(2, 5, 6)  # two views side by side
    path = save_debug_render("mask view/1", views, (0, 1))
    assert path is not None and path.parent == tmp_path / "renders" and path.name == "mask_view_1.png"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img.shape == (5, 12) and img.dtype == np.uint8
    assert img[0, 0] == 0 and img[-1, -1] == 255
    rgb = save_debug_render("rgb", torch.tensor([[[1.0, 0.0, 0.0]]]))
    assert cv2.imread(str(rgb))[0, 0].tolist() == [0, 0, 255]  # stored as BGR


def test_to_uint8_ignores_non_finite():
    out = to_uint8(np.array([[0.0, np.inf], [np.nan, 2.0]]))
    assert out.tolist() == [[0, 0], [0, 255]]
