"""The planar scene of the synthetic rig: pad, marker frame, pedestal, table and
green surround, as axis-aligned boxes intersected exactly by rays.

World frame (FORMATS.md): metres, origin at the pad centre, pad plane z = 0,
+z down through the pad (so "below the pad" is larger z). The pieces:

- the Sensel Morph device: its top face at z = 0 over |x| <= 0.125,
  |y| <= 0.08475 m (240 x 169.5 mm body; the sensing rectangle 240 x 137.5 mm
  carries the paper texture overlay, the rest is the dark bezel), 6.5 mm thick;
- the marker frame: a black plate under and around the device (|x| <= 0.175,
  |y| <= 0.115 m) carrying the nine IR LEDs (`egopressure.rig.markers`);
- the pedestal (tripod head and column) down to the table at z = 0.28 m;
- the table and the walls, covered in chroma-key green cloth.

`PlanarScene.cast` returns, per ray, the hit distance, point, outward normal
and material; `PlanarScene.shade_albedo` the colour (linear RGB) and IR albedo
of the hit points, from procedural textures (four pad overlays: white, green,
dark wood, light wood; cloth with folds).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from egopressure.rig.pad import PAD_HEIGHT_M, PAD_WIDTH_M

PAD_TEXTURES: tuple[str, ...] = ("white", "green", "dark_wood", "light_wood")
"""The four texture overlays printed on paper and placed over the pad (paper, Data capture setup)."""

DEVICE_HALF_M = (0.125, 0.08475)
"""Half extents (x, y) of the Sensel Morph body, metres."""
DEVICE_THICKNESS_M = 0.0065
"""Thickness of the Sensel Morph body below the sensing surface, metres."""
FRAME_X_M = (-0.175, 0.175)
"""x extent of the marker frame plate, metres."""
FRAME_Y_M = (-0.115, 0.102)
"""y extent of the marker frame plate, metres (narrow on the participant's side, +y,
so a hand can grasp the pad's near edge)."""
FRAME_THICKNESS_M = 0.006
TABLE_Z_M = 0.28
"""z of the table top (the pedestal's foot), metres below the pad surface."""

# Material ids (per hit).
M_NONE, M_OVERLAY, M_BEZEL, M_FRAME, M_DARK, M_PEDESTAL, M_CLOTH, M_CEILING = range(8)
MATERIAL_NAMES = ("none", "overlay", "bezel", "frame", "dark", "pedestal", "cloth", "ceiling")

# Colour albedo (linear RGB) and IR albedo (~850 nm) of the uniform materials.
_ALBEDO = {
    M_NONE: (0.0, 0.0, 0.0), M_BEZEL: (0.035, 0.035, 0.04), M_FRAME: (0.018, 0.018, 0.02),
    M_DARK: (0.03, 0.03, 0.032), M_PEDESTAL: (0.07, 0.07, 0.075), M_CEILING: (0.25, 0.25, 0.25),
}
_IR_ALBEDO = {M_NONE: 0.0, M_OVERLAY: 0.8, M_BEZEL: 0.3, M_FRAME: 0.15, M_DARK: 0.2, M_PEDESTAL: 0.3,
              M_CLOTH: 0.6, M_CEILING: 0.4}
_OVERLAY_IR = {"white": 0.85, "green": 0.8, "dark_wood": 0.55, "light_wood": 0.7}
CHROMA_GREEN = np.array([0.05, 0.40, 0.10])
"""Linear RGB albedo of the chroma-key cloth."""
_ALBEDO_TABLE = np.zeros((len(MATERIAL_NAMES), 3), np.float32)
_IR_TABLE = np.zeros(len(MATERIAL_NAMES), np.float32)
for _m, _c in _ALBEDO.items():
    _ALBEDO_TABLE[_m] = _c
for _m, _a in _IR_ALBEDO.items():
    _IR_TABLE[_m] = _a


def over_device(xy: np.ndarray) -> np.ndarray:
    """(...,) bool: points (..., 2) world metres over the Sensel Morph's top face."""
    return (np.abs(xy[..., 0]) <= DEVICE_HALF_M[0]) & (np.abs(xy[..., 1]) <= DEVICE_HALF_M[1])


def over_frame(xy: np.ndarray) -> np.ndarray:
    """(...,) bool: points over the marker frame but not over the device."""
    return ((xy[..., 0] >= FRAME_X_M[0]) & (xy[..., 0] <= FRAME_X_M[1]) & (xy[..., 1] >= FRAME_Y_M[0])
            & (xy[..., 1] <= FRAME_Y_M[1]) & ~over_device(xy))


def over_sensing_area(xy: np.ndarray) -> np.ndarray:
    """(...,) bool: points over the 240 x 137.5 mm sensing rectangle."""
    return (np.abs(xy[..., 0]) <= PAD_WIDTH_M / 2) & (np.abs(xy[..., 1]) <= PAD_HEIGHT_M / 2)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box `lo` (3,) .. `hi` (3,) metres; `material` of its faces,
    `top` the material of its -z face (the face looking up at the cameras)."""

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: int
    top: int | None = None


def default_boxes() -> tuple[Box, ...]:
    dx, dy = DEVICE_HALF_M
    z1 = DEVICE_THICKNESS_M
    z2 = z1 + FRAME_THICKNESS_M
    return (
        Box("device", (-dx, -dy, 0.0), (dx, dy, z1), M_DARK, top=M_BEZEL),  # top zoned into overlay/bezel
        Box("marker_frame", (FRAME_X_M[0], FRAME_Y_M[0], z1), (FRAME_X_M[1], FRAME_Y_M[1], z2), M_DARK, top=M_FRAME),
        Box("tripod_head", (-0.05, -0.05, z2), (0.05, 0.05, z2 + 0.025), M_PEDESTAL),
        Box("pedestal", (-0.022, -0.022, z2 + 0.025), (0.022, 0.022, TABLE_Z_M), M_PEDESTAL),
        Box("table", (-0.9, -0.65, TABLE_Z_M), (0.9, 1.1, TABLE_Z_M + 0.03), M_CLOTH),
        Box("backdrop_far", (-0.9, -0.67, -1.3), (0.9, -0.65, TABLE_Z_M), M_CLOTH),
        Box("backdrop_left", (-0.92, -0.67, -1.3), (-0.9, 1.12, TABLE_Z_M), M_CLOTH),
        Box("backdrop_right", (0.9, -0.67, -1.3), (0.92, 1.12, TABLE_Z_M), M_CLOTH),
        Box("backdrop_back", (-0.9, 1.1, -1.3), (0.9, 1.12, TABLE_Z_M), M_CLOTH),
        Box("ceiling", (-0.92, -0.67, -1.32), (0.92, 1.12, -1.3), M_CEILING),
    )


@dataclass(frozen=True)
class SceneHit:
    """Ray hits, one per ray (N): distance `t` along the (unnormalised) ray,
    world `point` (N, 3), outward unit `normal` (N, 3), `material` (N,) int8
    (`M_NONE` and t = inf where nothing is hit), and the hit rectangle `face`
    (N,) int16 (-1: none) indexing `face_normal` (Fr, 3)."""

    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    material: np.ndarray
    face: np.ndarray
    face_normal: np.ndarray


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], octaves: tuple[tuple[int, float], ...]
                 ) -> np.ndarray:
    """Smooth noise (H, W) float32 in about [-1, 1]: a sum of bicubic-upsampled
    random grids (`octaves`: (cells along the larger side, amplitude))."""
    H, W = shape
    out = np.zeros((H, W), np.float32)
    for cells, amp in octaves:
        gh = max(2, int(round(cells * H / max(H, W))) + 2)
        gw = max(2, int(round(cells * W / max(H, W))) + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)
    return out / max(1e-6, float(np.abs(out).max()))


def overlay_texture(name: str, seed: int, px_per_m: float = 2000.0) -> np.ndarray:
    """Procedural texture of a pad overlay over the sensing rectangle, (H, W, 3)
    float32 linear RGB; row 0 at y = -0.06875, column 0 at x = -0.120 m."""
    if name not in PAD_TEXTURES:
        raise ValueError(f"pad texture must be one of {PAD_TEXTURES}, got {name!r}")
    rng = np.random.default_rng([int(seed), 0x7E, PAD_TEXTURES.index(name)])
    W, H = int(round(PAD_WIDTH_M * px_per_m)), int(round(PAD_HEIGHT_M * px_per_m))
    fibre = _value_noise(rng, (H, W), ((160, 1.0), (40, 0.5)))
    if name in ("white", "green"):
        base = np.array([0.80, 0.79, 0.75] if name == "white" else [0.10, 0.36, 0.15], np.float32)
        tex = base * (1 + 0.035 * fibre[..., None])
    else:
        # Wood grain: rings along x, warped by low-frequency noise.
        warp = _value_noise(rng, (H, W), ((6, 1.0), (14, 0.4)))
        x = np.arange(W, dtype=np.float32)[None, :] / px_per_m
        y = np.arange(H, dtype=np.float32)[:, None] / px_per_m
        rings = np.sin(2 * np.pi * (y * 38.0 + 0.004 * x * 60 + 0.9 * warp))
        streak = _value_noise(rng, (H, W), ((300, 1.0),))
        g = 0.5 + 0.5 * rings
        base = np.array([0.11, 0.055, 0.028] if name == "dark_wood" else [0.55, 0.37, 0.21], np.float32)
        dark = np.array([0.06, 0.03, 0.015] if name == "dark_wood" else [0.40, 0.25, 0.13], np.float32)
        tex = dark + (base - dark) * g[..., None] ** 0.6
        tex = tex * (1 + 0.06 * streak[..., None] + 0.02 * fibre[..., None])
    return np.clip(tex, 0, 1).astype(np.float32)


def cloth_texture(seed: int, size_px: int = 1024) -> np.ndarray:
    """Chroma-key cloth brightness multiplier (size, size) float32 around 1 with
    folds (low frequency) and weave (high frequency); tiles 2 x 2 m."""
    rng = np.random.default_rng([int(seed), 0xC107])
    folds = _value_noise(rng, (size_px, size_px), ((5, 1.0), (11, 0.5)))
    creases = np.abs(_value_noise(rng, (size_px, size_px), ((18, 1.0),)))
    weave = _value_noise(rng, (size_px, size_px), ((400, 1.0),))
    return (1.0 + 0.16 * folds - 0.06 * np.clip(1 - creases / 0.05, 0, 1) + 0.03 * weave).astype(np.float32)


CLOTH_TILE_M = 2.0


class PlanarScene:
    """The static scene: boxes, textures, exact ray casting and albedo lookup."""

    def __init__(self, texture: str = "white", seed: int = 0, boxes: tuple[Box, ...] | None = None):
        self.texture = texture
        self.seed = int(seed)
        self.boxes = default_boxes() if boxes is None else boxes
        self._lo = np.array([b.lo for b in self.boxes], dtype=np.float64)
        self._hi = np.array([b.hi for b in self.boxes], dtype=np.float64)

    @cached_property
    def overlay(self) -> np.ndarray:
        return overlay_texture(self.texture, self.seed)

    @cached_property
    def cloth(self) -> np.ndarray:
        return cloth_texture(self.seed)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> SceneHit:
        """Intersect rays `origin` (3,) + t `dirs` (N, 3) (world, not
        necessarily unit) with every box; nearest hit with t > 0.

        The camera is outside every box, so only a box's faces turned toward
        the origin can be hit first: each is an axis-aligned rectangle,
        intersected as a plane plus an in-rectangle test."""
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        d = np.asarray(dirs, dtype=np.float64)
        N = len(d)
        comp = [np.ascontiguousarray(d[:, k], dtype=np.float32) for k in range(3)]
        best_t = np.full(N, np.inf, np.float32)
        best_face = np.full(N, -1, np.int16)
        faces = []
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for i, (lo, hi) in enumerate(zip(self._lo, self._hi)):
                for k in range(3):
                    if o[k] < lo[k]:
                        c, sign = lo[k], -1.0
                    elif o[k] > hi[k]:
                        c, sign = hi[k], 1.0
                    else:
                        continue
                    j1, j2 = (k + 1) % 3, (k + 2) % 3
                    t = np.float32(c - o[k]) / comp[k]
                    a = np.float32(o[j1]) + t * comp[j1]
                    b = np.float32(o[j2]) + t * comp[j2]
                    hit = (t > 0) & (t < best_t) & (a >= lo[j1]) & (a <= hi[j1]) & (b >= lo[j2]) & (b <= hi[j2])
                    if hit.any():
                        best_t[hit] = t[hit]
                        best_face[hit] = len(faces)
                    faces.append((i, k, sign))
        best_t = best_t.astype(np.float64)
        ok = best_face >= 0
        point = np.full((N, 3), np.nan)
        for k in range(3):
            point[ok, k] = o[k] + best_t[ok] * d[ok, k]
        face_normal = np.zeros((len(faces) + 1, 3))
        face_material = np.full(len(faces) + 1, M_NONE, np.int8)
        for f, (i, k, sign) in enumerate(faces):
            face_normal[f, k] = sign
            b = self.boxes[i]
            face_material[f] = b.top if (b.top is not None and k == 2 and sign < 0) else b.material
        normal = face_normal[best_face]  # index -1 -> the zero row
        material = face_material[best_face]
        # Zone the device top: the sensing rectangle carries the overlay.
        dev = material == M_BEZEL
        if dev.any():
            sens = dev & (np.abs(point[:, 0]) <= PAD_WIDTH_M / 2) & (np.abs(point[:, 1]) <= PAD_HEIGHT_M / 2)
            material[sens] = M_OVERLAY
        return SceneHit(best_t, point, normal, material, best_face, face_normal[:-1])

    def albedo(self, hit: SceneHit) -> tuple[np.ndarray, np.ndarray]:
        """Colour albedo (N, 3) float32 linear RGB and IR albedo (N,) float32 of the hits."""
        mat = hit.material
        rgb = _ALBEDO_TABLE[mat]
        ir = _IR_TABLE[mat]
        sel = np.flatnonzero(mat == M_OVERLAY)
        if len(sel):
            tex = self.overlay
            H, W = tex.shape[:2]
            u = (hit.point[sel, 0] + PAD_WIDTH_M / 2) / PAD_WIDTH_M * W - 0.5
            v = (hit.point[sel, 1] + PAD_HEIGHT_M / 2) / PAD_HEIGHT_M * H - 0.5
            rgb[sel] = _sample(tex, u, v)
            ir[sel] = _OVERLAY_IR[self.texture]
        sel = np.flatnonzero(mat == M_CLOTH)
        if len(sel):
            p, n = hit.point[sel].astype(np.float32), hit.normal[sel]
            # In-plane coordinates of each surface (table: x, y; walls: the two other axes).
            side = np.abs(n[:, 0]) > 0.5
            a = np.where(side, p[:, 1], p[:, 0])
            b = np.where(np.abs(n[:, 2]) > 0.5, p[:, 1], p[:, 2]) + np.float32(0.37 * CLOTH_TILE_M) * side
            tex = self.cloth
            S = tex.shape[0]
            k = np.float32(S / CLOTH_TILE_M)
            u, v = a * k, b * k  # the texture wraps (BORDER_WRAP)
            f = _sample(tex[..., None], u, v, wrap=True)[:, 0]
            rgb[sel] = CHROMA_GREEN[None, :] * f[:, None]
            ir[sel] = _IR_ALBEDO[M_CLOTH] * f
        return rgb, ir


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Bilinear lookup of `tex` (H, W, C) at pixel coordinates u, v (N,) -> (N, C)."""
    return remap_points(tex, u, v, cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE)


def remap_points(img: np.ndarray, u: np.ndarray, v: np.ndarray, border: int = cv2.BORDER_REPLICATE,
                 value: float = 0.0) -> np.ndarray:
    """Bilinear `cv2.remap` of `img` (H, W[, C]) at N scattered pixel
    coordinates u, v -> (N, C) float32 (maps are folded into rows of 1024,
    cv2.remap's maps must stay below 32767 rows)."""
    N = len(u)
    if N == 0:
        return np.zeros((0, img.shape[2] if img.ndim == 3 else 1), np.float32)
    cols = 1024
    rows = -(-N // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:N] = u
    my[:N] = v
    out = cv2.remap(np.ascontiguousarray(img, dtype=np.float32), mx.reshape(rows, cols), my.reshape(rows, cols),
                    cv2.INTER_LINEAR, borderMode=border, borderValue=value)
    return out.reshape(rows * cols, -1)[:N]


__all__ = [
    "Box", "CHROMA_GREEN", "DEVICE_HALF_M", "DEVICE_THICKNESS_M", "FRAME_X_M", "FRAME_Y_M", "MATERIAL_NAMES", "PAD_TEXTURES",
    "PlanarScene", "SceneHit", "TABLE_Z_M", "cloth_texture", "default_boxes", "over_device", "over_frame", "over_sensing_area",
    "overlay_texture", "remap_points",
]
