"""Sensel Morph pressure pad: geometry, grid <-> world mapping, and units.

World frame (FORMATS.md): metres, origin at the centre of the sensing surface,
the pad is the plane z = 0, +z points down through the pad (the hand hovers at
z < 0). The sensing rectangle spans x in [-0.120, 0.120] m and
y in [-0.06875, 0.06875] m.

The force grid has 105 rows x 185 columns, row-major. Grid *corners* (col, row)
map onto the calibrated rectangle as (0, 0) -> (-x, -y) and (185, 105) ->
(+x, +y), so a cell is ~1.30 mm on the pad, while counts -> kPa uses the
sensor's own 1.25 mm cell pitch. Both are kept, as the release does: positions
from the corner mapping, pressure from the pitch.
"""

from __future__ import annotations

import numpy as np

PAD_WIDTH_M = 0.240
"""Width of the sensing rectangle along world x, metres."""
PAD_HEIGHT_M = 0.1375
"""Height of the sensing rectangle along world y, metres."""
GRID_ROWS = 105
"""Force grid rows (along world y)."""
GRID_COLS = 185
"""Force grid columns (along world x)."""
CELL_PITCH_M = 0.00125
"""The sensor's own cell pitch, metres: used for counts -> pressure only."""
COUNTS_PER_NEWTON = 1736.0
"""Raw sensor counts per newton of force on one cell."""
NOISE_FLOOR_KPA = 0.5
"""Pressure below this is sensor noise (paper, Data statistics)."""
PAD_RATE_HZ = 120.0
"""Pad frame rate."""
PAD_SENSOR_DELAY_US = 8000
"""Fixed delay between a pressure event and the OS timestamp of its frame, µs."""

KPA_PER_COUNT = 1.0 / COUNTS_PER_NEWTON / CELL_PITCH_M**2 / 1000.0
"""kPa per raw count on one cell (~0.3687)."""


def counts_to_kpa(counts: np.ndarray) -> np.ndarray:
    """Raw force counts (any shape) -> pressure in kPa per cell (same shape)."""
    return np.asarray(counts, dtype=np.float32) * np.float32(KPA_PER_COUNT)


def kpa_to_counts(kpa: np.ndarray) -> np.ndarray:
    """Pressure in kPa (any shape) -> raw force counts (same shape)."""
    return np.asarray(kpa, dtype=np.float32) / np.float32(KPA_PER_COUNT)


def apply_noise_floor(counts: np.ndarray, floor_kpa: float = NOISE_FLOOR_KPA) -> np.ndarray:
    """Zero the readings below `floor_kpa` (counts in, counts out, same shape)."""
    counts = np.asarray(counts, dtype=np.float32)
    return np.where(counts_to_kpa(counts) < floor_kpa, np.float32(0), counts)


def grid_to_pad_xy(col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous grid coordinates -> pad-plane world coordinates (metres).

    `col` in [0, 185] and `row` in [0, 105] are *corner* coordinates: cell (r, c)
    spans [c, c+1] x [r, r+1] and its centre is (c + 0.5, r + 0.5).
    Returns (x, y) with the input's shape; z is 0 on the pad.
    """
    x = -PAD_WIDTH_M / 2 + np.asarray(col, dtype=np.float64) * (PAD_WIDTH_M / GRID_COLS)
    y = -PAD_HEIGHT_M / 2 + np.asarray(row, dtype=np.float64) * (PAD_HEIGHT_M / GRID_ROWS)
    return x, y


def pad_xy_to_grid(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pad-plane world coordinates (metres) -> continuous grid (col, row); inverse of
    `grid_to_pad_xy`."""
    col = (np.asarray(x, dtype=np.float64) + PAD_WIDTH_M / 2) * (GRID_COLS / PAD_WIDTH_M)
    row = (np.asarray(y, dtype=np.float64) + PAD_HEIGHT_M / 2) * (GRID_ROWS / PAD_HEIGHT_M)
    return col, row


def cell_centres() -> np.ndarray:
    """World positions of every cell centre, (105, 185, 3) metres, z = 0."""
    cols, rows = np.meshgrid(np.arange(GRID_COLS) + 0.5, np.arange(GRID_ROWS) + 0.5)
    x, y = grid_to_pad_xy(cols, rows)
    return np.stack([x, y, np.zeros_like(x)], axis=-1)


def pad_corners_world() -> np.ndarray:
    """The four corners of the sensing rectangle, (4, 3) metres, in grid-corner
    order (0, 0), (185, 0), (185, 105), (0, 105)."""
    cols = np.array([0, GRID_COLS, GRID_COLS, 0], dtype=np.float64)
    rows = np.array([0, 0, GRID_ROWS, GRID_ROWS], dtype=np.float64)
    x, y = grid_to_pad_xy(cols, rows)
    return np.stack([x, y, np.zeros(4)], axis=-1)


def grid_corners() -> np.ndarray:
    """Grid-corner (col, row) coordinates matching `pad_corners_world`, (4, 2)."""
    return np.array([[0, 0], [GRID_COLS, 0], [GRID_COLS, GRID_ROWS], [0, GRID_ROWS]], dtype=np.float64)
