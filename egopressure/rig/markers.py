"""The active IR markers on the pad's frame: their layout and its JSON form.

The rig carries nine active IR LEDs on the frame around the pad's sensing
area (paper, supplementary "Details about Active IR Marker"). They serve
twice: switched on at `t0` and off at `t1` they synchronise every camera with
the OS clock (`egopressure.sync`), and their asymmetric layout lets the
head-mounted camera identify each of them and compute its pose by PnP
(`egopressure.tracking`).

Positions are world metres (FORMATS.md: origin at the pad centre, pad plane
z = 0, +z down through the pad, so a marker a few mm above the pad has a
slightly negative z). `markers.json` of a raw session (docs/raw-session.md):

```json
{"markers": [{"id": "M", "position": [x, y, z]}, ...]}
```

`default_marker_layout()` is the layout the rig simulator renders; it is
designed for the paper's Algorithm "Identify Marker" (see its docstring and
`egopressure.tracking.marker_rules`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PAPER_MARKER_IDS: tuple[str, ...] = ("M", "0", "1", "2", "3", "4", "5", "L", "R")
"""The paper's marker labels (Algorithm "Identify Marker"), in `markers.json` order."""

DEFAULT_MARKER_HEIGHT_M = -0.003
"""z of the default markers: 3 mm above the pad surface (the LEDs sit on the frame)."""


class MarkerLayoutError(ValueError):
    """A marker layout (or its `markers.json`) is invalid; the message names the field."""


@dataclass(frozen=True)
class MarkerLayout:
    """A set of IR markers at known world positions.

    - `ids`: (N,) marker labels, unique strings (the paper's "M", "0".."5", "L", "R").
    - `positions`: (N, 3) float64, world metres.
    """

    ids: tuple[str, ...]
    positions: np.ndarray

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.ids)
        pos = np.array(self.positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise MarkerLayoutError(f"marker positions must be (N, 3) metres, got shape {pos.shape}")
        if len(ids) != len(pos):
            raise MarkerLayoutError(f"{len(ids)} marker ids but {len(pos)} positions")
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise MarkerLayoutError(f"marker ids must be unique; repeated: {dup}")
        if not np.all(np.isfinite(pos)):
            raise MarkerLayoutError("marker positions must be finite")
        pos.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "positions", pos)

    def __len__(self) -> int:
        return len(self.ids)

    def index(self, marker_id: str) -> int:
        """Row of marker `marker_id` in `ids` / `positions`."""
        try:
            return self.ids.index(str(marker_id))
        except ValueError:
            raise KeyError(f"no marker {marker_id!r} in the layout (ids: {', '.join(self.ids)})") from None

    def position(self, marker_id: str) -> np.ndarray:
        """(3,) world metres of one marker."""
        return self.positions[self.index(marker_id)]

    def subset(self, marker_ids) -> "MarkerLayout":
        """The layout restricted to `marker_ids` (in that order)."""
        rows = [self.index(i) for i in marker_ids]
        return MarkerLayout(tuple(self.ids[r] for r in rows), self.positions[rows])

    # -- the marker plane ----------------------------------------------------

    def plane_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Best-fit plane of the markers: origin (3,) metres (the markers'
        centroid) and in-plane basis (2, 3), orthonormal rows e1, e2.

        The basis is oriented so that e1 x e2 points along +z (into the pad,
        away from every camera in the upper hemisphere); for a layout parallel
        to the pad it is world x and y. A camera looking at the pad from above
        then maps plane coordinates to pixels with positive orientation (no
        mirroring), which the identification relies on.
        """
        origin = self.positions.mean(axis=0)
        centred = self.positions - origin
        if len(self) >= 3:
            _, s, vt = np.linalg.svd(centred, full_matrices=True)
            normal = vt[2]
        else:
            normal = np.array([0.0, 0.0, 1.0])
        if normal[2] < 0:
            normal = -normal
        if abs(normal[2]) < 1e-12:  # a layout standing upright: keep a stable orientation
            normal = np.array([0.0, 0.0, 1.0])
        # e1: world x projected into the plane (y if x is normal to it).
        ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = ref - normal * (ref @ normal)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        return origin, np.stack([e1, e2])

    def plane_coordinates(self) -> np.ndarray:
        """(N, 2) metres: the markers in the `plane_frame` basis."""
        origin, basis = self.plane_frame()
        return (self.positions - origin) @ basis.T

    def planarity_m(self) -> float:
        """Largest distance of a marker from the best-fit plane, metres."""
        origin, basis = self.plane_frame()
        normal = np.cross(basis[0], basis[1])
        return float(np.max(np.abs((self.positions - origin) @ normal))) if len(self) else 0.0

    # -- markers.json --------------------------------------------------------

    def to_json(self) -> dict:
        """The `markers.json` object: {"markers": [{"id", "position"}, ...]}."""
        return {"markers": [{"id": i, "position": [float(v) for v in p]} for i, p in zip(self.ids, self.positions)]}

    @staticmethod
    def from_json(d: dict, path: str | os.PathLike = "markers.json") -> "MarkerLayout":
        """Parse a `markers.json` object; errors name `path` and the field."""
        if not isinstance(d, dict) or "markers" not in d:
            raise MarkerLayoutError(f"{path}: field 'markers' is missing")
        items = d["markers"]
        if not isinstance(items, list) or not items:
            raise MarkerLayoutError(f"{path}: 'markers' must be a non-empty list")
        ids, pos = [], []
        for k, m in enumerate(items):
            if not isinstance(m, dict) or "id" not in m or "position" not in m:
                raise MarkerLayoutError(f"{path}: markers[{k}] needs fields 'id' and 'position'")
            p = m["position"]
            if not isinstance(p, (list, tuple)) or len(p) != 3:
                raise MarkerLayoutError(f"{path}: markers[{k}].position must be [x, y, z] metres, got {p!r}")
            ids.append(str(m["id"]))
            pos.append([float(v) for v in p])
        try:
            return MarkerLayout(tuple(ids), np.array(pos))
        except MarkerLayoutError as exc:
            raise MarkerLayoutError(f"{path}: {exc}") from None

    def save(self, path: str | os.PathLike) -> None:
        """Write `markers.json`."""
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")

    @staticmethod
    def load(path: str | os.PathLike) -> "MarkerLayout":
        """Read `markers.json`."""
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise MarkerLayoutError(f"{p}: file does not exist") from None
        except json.JSONDecodeError as exc:
            raise MarkerLayoutError(f"{p}: invalid JSON ({exc})") from None
        return MarkerLayout.from_json(d, p)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MarkerLayout):
            return NotImplemented
        return self.ids == other.ids and np.array_equal(self.positions, other.positions)

    def __hash__(self) -> int:
        return hash((self.ids, self.positions.tobytes()))


def default_marker_layout(height_m: float = DEFAULT_MARKER_HEIGHT_M) -> MarkerLayout:
    """The rig's nine markers, on the frame just outside the 240 x 137.5 mm
    sensing area (|x| <= 0.152 m, |y| <= 0.100 m), all at z = `height_m`.

    Designed for the paper's Algorithm "Identify Marker" (plan view, world x
    to the right, y down, as the pad appears to a camera above it):

    ```
        4 ------------------ 2 ------------------ M --- 0     y = -0.090
        3                                                  L  y ~ -0.005
                                                       R      y = +0.080
                         5          1                         y ~ +0.100
    ```

    - M and 0 are the uniquely closest pair (32 mm; every other pair is at
      least 2.5 times as far apart); the seven others all lie on one side of
      the vector M -> 0 (its right in the image), which orients the pair.
    - 0, M, 2, 4 are collinear (the far frame edge); 2 is closer to M than 4.
    - L is the marker closest to that line on 0's side of M.
    - Of 3, 5, 1, R, the line from 0 through the centroid of all nine markers
      has 3 alone on one side; 5 is the closest to that line; of the last two,
      1 is closer to the line 2-5 than R.

    The positions were tuned so that the paper's program alone labels all
    nine markers correctly from ~98 % of a grid of upper-hemisphere views
    (elevation 30-90 deg, distance 0.35-0.7 m); the verified hypothesis
    search of `egopressure.tracking.identify` covers the rest.
    """
    xy = {
        "M": (0.100, -0.090),
        "0": (0.132, -0.090),
        "1": (0.035, 0.095),
        "2": (-0.035, -0.090),
        "3": (-0.150, -0.005),
        "4": (-0.150, -0.090),
        "5": (-0.050, 0.100),
        "L": (0.152, -0.010),
        "R": (0.135, 0.080),
    }
    pos = np.array([[*xy[i], height_m] for i in PAPER_MARKER_IDS], dtype=np.float64)
    return MarkerLayout(PAPER_MARKER_IDS, pos)
