"""Image formation of the synthetic rig: colour, depth, IR and hand masks.

Each sensor is rendered at its `SensorModel` sample positions (the ideal
pinhole coordinates of its distorted pixel centres), so every image is
consistently distorted:

- the planar scene by exact ray-box intersection (`PlanarScene.cast`; the
  static sensors' backgrounds are computed once, `scene_background`);
- the hand (and the forearm sleeve) by the numpy z-buffer rasterizer
  (`egopressure.synth.raster`), composited against the scene by depth.

Colour: Lambertian shading from two overhead light tubes plus ambient, the
hand's shadows on the pad, sRGB tone curve, sensor noise, a slight optical
blur (the caller JPEG-encodes). Depth: camera Z of the depth sensor in mm with
Azure-Kinect-like depth-dependent noise (~1.5 mm at 0.5 m) and holes (grazing
angles, depth discontinuities with flying pixels, low IR return, saturated
IR). IR: active illumination ~ albedo * cos / range^2 with shot noise, and the
lit, visible IR markers as saturated blobs a few pixels wide.

The hand mask is the set of colour pixels where the hand is the front-most
surface (occluded by the pad or the sleeve -> not hand).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from egopressure.synth.raster import Fragments, rasterize
from egopressure.synth.rig import SensorModel
from egopressure.synth.scene import DEVICE_THICKNESS_M, FRAME_THICKNESS_M, PlanarScene, remap_points

LIGHTS: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((0.25, 0.35, -1.0), 0.75),
    ((-0.45, -0.3, -1.0), 0.35),
)
"""Directional lights (direction toward the light, world; intensity): the light tubes above the rig."""
AMBIENT = 0.32
"""Ambient light (fraction of a unit light)."""
COLOR_GAIN = 0.85
"""Exposure: linear radiance -> [0, 1] before the sRGB curve."""
IR_GAIN = 620.0
"""IR counts for albedo 1, normal incidence, range 1 m (albedo 0.8 at 0.5 m -> ~2000)."""
IR_SATURATION = 65535
"""Saturated IR value (the markers)."""
MARKER_BEAM_HALF_ANGLE_DEG = 75.0
"""Half of the IR LEDs' 150 deg beam angle (paper, Details about Active IR Marker)."""
LED_RADIUS_M = 0.0025
"""Radius of an LED housing seen in colour images, metres."""

SLEEVE_ALBEDO = np.array([0.022, 0.022, 0.026])
"""Linear RGB albedo of the black hand stocking (the forearm sleeve)."""
SLEEVE_IR_ALBEDO = 0.25
"""IR albedo of the stocking."""

SHADOW_EXTENT_M = (0.20, 0.14)
"""Half extents (x, y) of the shadow maps on the pad plane, metres."""
SHADOW_CELL_M = 0.002


_NOISE_BANKS: dict[tuple, np.ndarray] = {}
_BANK_MARGIN = 48


def _bank(kind: str, shape: tuple[int, ...]) -> np.ndarray:
    """A fixed block of float32 noise (standard normal or uniform [0, 1)),
    `_BANK_MARGIN` larger than `shape` in its first two axes (cached per process)."""
    key = (kind, shape)
    if key not in _NOISE_BANKS:
        big = (shape[0] + _BANK_MARGIN, shape[1] + _BANK_MARGIN, *shape[2:])
        g = np.random.default_rng([0xB4A7, len(kind), *shape])
        _NOISE_BANKS[key] = (g.standard_normal(big, dtype=np.float32) if kind == "normal"
                             else g.random(big, dtype=np.float32))
        _NOISE_BANKS[key].setflags(write=False)
    return _NOISE_BANKS[key]


def sensor_noise(rng: np.random.Generator, kind: str, shape: tuple[int, ...]) -> np.ndarray:
    """Per-frame noise of `shape` (read-only view): a window of a fixed noise
    bank at an offset drawn from `rng` (flipped for normal noise). Cheap, and
    deterministic in `rng` alone."""
    bank = _bank(kind, shape)
    dy, dx = (int(v) for v in rng.integers(0, _BANK_MARGIN, 2))
    win = bank[dy:dy + shape[0], dx:dx + shape[1]]
    if kind == "normal" and rng.random() < 0.5:
        win = win[::-1, ::-1]
    return win


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


LIGHT_DIRS = np.stack([_unit(d) for d, _ in LIGHTS])
LIGHT_POWER = np.array([p for _, p in LIGHTS])


@dataclass(frozen=True)
class NoiseParams:
    """Sensor artefact levels (1.0 = the default realistic level, 0 = none)."""

    color_noise: float = 1.0
    """Scale of the colour sensor noise (std ~1.6 of 255 at 1.0)."""
    depth_noise: float = 1.0
    """Scale of the depth noise (std 0.6 + 3.6 z^2 mm, z in metres, at 1.0)."""
    depth_holes: float = 1.0
    """Scale of the invalid-pixel probabilities (discontinuities, dropouts)."""
    ir_noise: float = 1.0
    """Scale of the IR shot noise."""
    blur_sigma_px: float = 0.6
    """Optical blur of the colour image, pixels (0: none)."""


@dataclass(frozen=True)
class Background:
    """The planar scene seen by one sensor from one pose, (H, W) per field.

    - `depth`: camera Z, metres (+inf where nothing is hit);
    - `albedo` (H, W, 3) linear RGB; `ir_albedo`;
    - `lambert` (L, H, W): max(0, n . l) per light; `cos_view`: |n . view| (IR);
    - `pad_xy` (P, 2) world xy and `pad_index` (P,) flat pixel indices of the
      pixels on pad-level surfaces (receiving the hand's shadows);
    - `range_scale`: range / Z of each pixel's ray;
    - `radiance` (H * W, 3): shaded colour without the hand's shadows (linear).
    """

    depth: np.ndarray
    albedo: np.ndarray
    ir_albedo: np.ndarray
    lambert: np.ndarray
    cos_view: np.ndarray
    pad_xy: np.ndarray
    pad_index: np.ndarray
    range_scale: np.ndarray
    radiance: np.ndarray


def scene_background(scene: PlanarScene, sensor: SensorModel, R: np.ndarray, T: np.ndarray) -> Background:
    """Ray-cast the planar scene for `sensor` at world -> sensor pose (R, T)."""
    H, W = sensor.size
    rays_cam = sensor.rays.reshape(-1, 3)
    dirs = rays_cam @ np.asarray(R)  # R^T d for each row: world directions
    origin = -np.asarray(R).T @ np.asarray(T)
    hit = scene.cast(origin, dirs)
    albedo, ir = scene.albedo(hit)
    # Per hit rectangle (axis-aligned normals): Lambert terms and the normal's axis.
    fn = np.concatenate([hit.face_normal, np.zeros((1, 3))])
    lam = np.clip(LIGHT_DIRS @ fn.T, 0, None).astype(np.float32)[:, hit.face]  # (L, N)
    cos_view = (np.abs(np.einsum("ij,ij->i", hit.normal, dirs)) / sensor.ray_norm.reshape(-1)).astype(np.float32)
    pz = np.nan_to_num(hit.point[:, 2], nan=-1.0)
    pad_level = (hit.normal[:, 2] < -0.5) & (pz > -1e-6) & (pz < DEVICE_THICKNESS_M + FRAME_THICKNESS_M + 1e-6)
    idx = np.flatnonzero(pad_level)
    return Background(
        depth=hit.t.reshape(H, W).astype(np.float32),
        albedo=albedo.reshape(H, W, 3),
        ir_albedo=ir.reshape(H, W),
        lambert=lam.reshape(len(LIGHTS), H, W),
        cos_view=cos_view.reshape(H, W),
        pad_xy=hit.point[idx, :2].astype(np.float32),
        pad_index=idx,
        range_scale=sensor.ray_norm.astype(np.float32),
        radiance=(albedo * (AMBIENT + LIGHT_POWER.astype(np.float32) @ lam)[:, None]).astype(np.float32),
    )


@dataclass(frozen=True)
class MeshLayer:
    """The hand and the forearm sleeve as one triangle mesh (world metres).

    - `verts` (V, 3), `faces` (F, 3), `normals` (V, 3) unit;
    - `albedo` (V, 3) linear RGB, `ir_albedo` (V,);
    - `is_hand` (F,) bool: the face belongs to the hand (not the sleeve);
    - `cull` (F,) bool: back-face culling applies (closed parts: the sleeve).
    """

    verts: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    ir_albedo: np.ndarray
    is_hand: np.ndarray
    cull: np.ndarray | bool = False


def rasterize_mesh(mesh: MeshLayer, sensor: SensorModel, R: np.ndarray, T: np.ndarray) -> Fragments:
    """Perspective z-buffer of `mesh` at the sensor's distorted pixel centres."""
    p = mesh.verts @ np.asarray(R).T + np.asarray(T)
    ideal, dist = sensor.project(p)
    return rasterize(sensor.ideal, ideal, dist, p[:, 2], mesh.faces, perspective=True, cull_backfaces=mesh.cull,
                     plane_to_out=sensor.ideal_to_distorted, sample_bounds=sensor.sample_bounds)


@dataclass(frozen=True)
class ShadowMaps:
    """Per light, the hand's shadow on the pad plane: (L, Hs, Ws) visibility in
    [0, 1] (1 = lit) over |x| <= SHADOW_EXTENT_M[0], |y| <= SHADOW_EXTENT_M[1]."""

    visibility: np.ndarray = field(default_factory=lambda: np.ones((len(LIGHTS), 1, 1), np.float32))

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """(L, N) visibility at world xy (N, 2)."""
        L, Hs, Ws = self.visibility.shape
        if Hs == 1:
            return np.ones((L, len(xy)), np.float32)
        u = (xy[:, 0] + SHADOW_EXTENT_M[0]) / SHADOW_CELL_M - 0.5
        v = (xy[:, 1] + SHADOW_EXTENT_M[1]) / SHADOW_CELL_M - 0.5
        stack = np.ascontiguousarray(np.moveaxis(self.visibility, 0, -1))
        return remap_points(stack, u, v, cv2.BORDER_CONSTANT, 1.0).T


def hand_shadow_maps(verts: np.ndarray, faces: np.ndarray, strength: float = 0.85) -> ShadowMaps:
    """Shadows of a mesh (world (V, 3), above the pad) cast by each light onto
    the plane z = 0, softened with the height of the occluder."""
    Ws = int(round(2 * SHADOW_EXTENT_M[0] / SHADOW_CELL_M))
    Hs = int(round(2 * SHADOW_EXTENT_M[1] / SHADOW_CELL_M))
    xs = -SHADOW_EXTENT_M[0] + (np.arange(Ws) + 0.5) * SHADOW_CELL_M
    ys = -SHADOW_EXTENT_M[1] + (np.arange(Hs) + 0.5) * SHADOW_CELL_M
    gx, gy = np.meshgrid(xs, ys)
    samples = np.stack([gx, gy], axis=-1)
    vis = []
    for d in LIGHT_DIRS:
        s = np.minimum(verts[:, 2], 0.0) / d[2]  # >= 0: distance along -d to the plane
        xy = verts[:, :2] - s[:, None] * d[None, :2]
        px = np.stack([(xy[:, 0] + SHADOW_EXTENT_M[0]) / SHADOW_CELL_M - 0.5,
                       (xy[:, 1] + SHADOW_EXTENT_M[1]) / SHADOW_CELL_M - 0.5], axis=-1)
        fr = rasterize(samples, xy, px, -verts[:, 2], faces, perspective=False)
        cov = fr.covered.astype(np.float32)
        # Penumbra grows with the occluder's height above the pad (~ light tube width).
        height = float(np.mean(fr.depth[fr.covered])) if fr.covered.any() else 0.0  # metres above the pad
        sigma = 1.0 + 0.06 * height / SHADOW_CELL_M
        soft = cv2.GaussianBlur(cov, (0, 0), sigma)
        vis.append(1.0 - strength * soft)
    return ShadowMaps(np.stack(vis).astype(np.float32))


def _srgb_exact(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


_SRGB_LUT_SIZE = 8192
_SRGB_LUT = _srgb_exact((np.arange(_SRGB_LUT_SIZE, dtype=np.float64) + 0.5) / _SRGB_LUT_SIZE).astype(np.float32)


def _srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB tone curve of linear values (clipped to [0, 1]), by a lookup table."""
    idx = np.clip(x * _SRGB_LUT_SIZE, 0, _SRGB_LUT_SIZE - 1).astype(np.int32)
    return _SRGB_LUT[idx]


@dataclass(frozen=True)
class MarkerState:
    """The IR markers at one exposure: world `positions` (N, 3) and `lit` (N,) bool
    (the controller's state; visibility per camera is decided when rendering)."""

    positions: np.ndarray
    lit: np.ndarray


def render_color(sensor: SensorModel, R: np.ndarray, T: np.ndarray, bg: Background, mesh: MeshLayer | None,
                 shadows: ShadowMaps, markers: MarkerState | None, rng: np.random.Generator,
                 noise: NoiseParams = NoiseParams()) -> tuple[np.ndarray, np.ndarray]:
    """One colour image: (BGR uint8 (H, W, 3), hand mask (H, W) bool)."""
    H, W = sensor.size
    # Scene radiance; the hand's shadows darken the pad-level pixels they reach.
    rgb = bg.radiance.copy()
    if len(bg.pad_index):
        vis = shadows.lookup(bg.pad_xy)  # (L, P)
        dark = (vis < 0.999).any(axis=0)
        if dark.any():
            idx = bg.pad_index[dark]
            lam = bg.lambert.reshape(len(LIGHTS), -1)[:, idx] * vis[:, dark]
            rgb[idx] = bg.albedo.reshape(-1, 3)[idx] * (AMBIENT + LIGHT_POWER.astype(np.float32) @ lam)[:, None]
    mask = np.zeros(H * W, bool)
    frag = None
    if mesh is not None:
        frag = rasterize_mesh(mesh, sensor, R, T)
        vis = (frag.face.reshape(-1) >= 0) & (frag.depth.reshape(-1) < bg.depth.reshape(-1))
        if vis.any():
            sel = np.flatnonzero(vis)
            f = frag.face.reshape(-1)[sel]
            b = frag.bary.reshape(-1, 3)[sel]
            tri = mesh.faces[f]
            n = (mesh.normals[tri] * b[..., None]).sum(axis=1)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            alb = (mesh.albedo[tri] * b[..., None]).sum(axis=1)
            # Two-sided: a face seen from behind (through the wrist opening) is lit as its front.
            view = sensor.rays.reshape(-1, 3)[sel] @ np.asarray(R)
            view /= np.linalg.norm(view, axis=1, keepdims=True)
            flip = (n * view).sum(axis=1) > 0
            n[flip] = -n[flip]
            lam_h = np.clip(n @ LIGHT_DIRS.T, 0, None)
            shade_h = AMBIENT + lam_h @ LIGHT_POWER
            # A faint skin sheen (Blinn-Phong) for the hand.
            half = LIGHT_DIRS[None, :, :] - view[:, None, :]
            half /= np.linalg.norm(half, axis=2, keepdims=True)
            spec = (np.clip((n[:, None, :] * half).sum(axis=2), 0, None) ** 24) @ LIGHT_POWER
            rgb[sel] = alb * shade_h[:, None] + 0.035 * spec[:, None] * mesh.is_hand[f][:, None]
            mask[sel] = mesh.is_hand[f]
    img = _srgb(rgb * np.float32(COLOR_GAIN)).reshape(H, W, 3)
    if markers is not None:
        _draw_led_housings(img, sensor, R, T, markers, frag, bg)
    if noise.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), noise.blur_sigma_px)
    img = img * np.float32(255.0)
    if noise.color_noise > 0:
        img += sensor_noise(rng, "normal", img.shape) * np.float32(1.6 * noise.color_noise)
    img += np.float32(0.5)  # round, then truncate
    np.clip(img, 0, 255, out=img)
    bgr = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2BGR)
    return bgr, mask.reshape(H, W)


_LED_CACHE: dict[tuple, list] = {}


def _led_footprints(sensor: SensorModel, R, T, markers: MarkerState) -> list:
    """Per visible LED housing: (y0, y1, x0, x1, coverage (h, w) float32, camera Z);
    cached per (sensor, pose) (static cameras compute it once)."""
    R, T = np.asarray(R), np.asarray(T)
    # by the sensor's content, not id(sensor): a collected sensor's id is reused by the next one, whose image
    # size may differ (a test order once served one camera's footprints to another: a broadcast error)
    i = sensor.intr
    key = (sensor.size, i.fx, i.fy, i.cx, i.cy, np.asarray(i.dist).tobytes(), R.tobytes(), T.tobytes(),
           markers.positions.tobytes())
    if key in _LED_CACHE:
        return _LED_CACHE[key]
    H, W = sensor.size
    out = []
    p = markers.positions @ R.T + T
    front = p[:, 2] > 0.05
    if front.any():
        _, uv = sensor.project(p[front])
        rad = LED_RADIUS_M * sensor.intr.fx / p[front, 2]
        for (u, v), r, z in zip(uv, rad, p[front, 2]):
            x0, x1 = int(np.floor(u - r - 1)), int(np.ceil(u + r + 1))
            y0, y1 = int(np.floor(v - r - 1)), int(np.ceil(v + r + 1))
            if x1 < 0 or y1 < 0 or x0 >= W or y0 >= H:
                continue
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
            yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
            cover = np.clip(r + 0.5 - np.hypot(xx - u, yy - v), 0, 1).astype(np.float32)
            out.append((y0, y1 + 1, x0, x1 + 1, cover, float(z)))
    if len(_LED_CACHE) > 64:
        _LED_CACHE.pop(next(iter(_LED_CACHE)))
    _LED_CACHE[key] = out
    return out


def _draw_led_housings(img: np.ndarray, sensor: SensorModel, R, T, markers: MarkerState, frag: Fragments | None,
                       bg: Background) -> None:
    """Small light-grey LED housings at the markers (colour images; unlit and
    lit look alike: the colour camera's IR-cut filter hides the IR). The hand
    in front of a housing hides it."""
    for y0, y1, x0, x1, cover, z in _led_footprints(sensor, R, T, markers):
        c = cover
        if frag is not None:
            c = cover * (frag.depth[y0:y1, x0:x1] > z - 0.002)
        win = img[y0:y1, x0:x1]
        win += (np.float32(0.78) - win) * c[..., None]


def render_depth_ir(sensor: SensorModel, R: np.ndarray, T: np.ndarray, bg: Background, mesh: MeshLayer | None,
                    markers: MarkerState | None, rng: np.random.Generator, noise: NoiseParams = NoiseParams()
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One depth sensor exposure: depth (H, W) uint16 mm (0 = invalid), IR (H, W)
    uint16, and the markers drawn: visible (N,) bool and their distorted pixel
    centres (N, 2) (NaN behind the sensor)."""
    H, W = sensor.size
    z = bg.depth.copy()
    ir_alb = bg.ir_albedo.copy()
    cosv = bg.cos_view.copy()
    frag = None
    if mesh is not None:
        frag = rasterize_mesh(mesh, sensor, R, T)
        front = frag.covered & (frag.depth < z)
        if front.any():
            f = frag.face[front]
            b = frag.bary[front]
            tri = mesh.faces[f]
            n = (mesh.normals[tri] * b[..., None]).sum(axis=1)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            view = sensor.rays[front] @ np.asarray(R)
            view /= np.linalg.norm(view, axis=1, keepdims=True)
            cosv[front] = np.abs((n * view).sum(axis=1))
            ir_alb[front] = (mesh.ir_albedo[tri] * b).sum(axis=1)
            z[front] = frag.depth[front]
    valid = np.isfinite(z)
    zf = np.where(valid, z, 0.0).astype(np.float32)
    rng_m = zf * bg.range_scale
    # Active IR: albedo * cos / range^2, shot noise.
    with np.errstate(divide="ignore", invalid="ignore"):
        ir = np.where(valid, IR_GAIN * ir_alb * cosv / np.maximum(rng_m, 0.05) ** 2, 0.0)
    if noise.ir_noise > 0:
        ir = ir + sensor_noise(rng, "normal", ir.shape) * noise.ir_noise * (np.sqrt(np.maximum(ir, 0)) * 1.2 + 4.0)
    ir = np.clip(ir, 0, IR_SATURATION - 1)
    # Depth noise: depth-dependent, worse at oblique incidence.
    sigma_mm = (0.6 + 3.6 * zf * zf) / np.sqrt(np.maximum(cosv, 0.25))
    d_mm = zf * 1000.0
    if noise.depth_noise > 0:
        d_mm = d_mm + sensor_noise(rng, "normal", d_mm.shape) * sigma_mm * noise.depth_noise
    invalid = ~valid | (cosv < 0.1) | (ir < 25.0)
    if noise.depth_holes > 0:
        # Depth discontinuities: invalid or flying pixels (mixed returns).
        zz = np.where(valid, z, 10.0).astype(np.float32)
        k = np.ones((3, 3), np.uint8)
        zmax = cv2.dilate(zz, k)
        zmin = cv2.erode(zz, k)
        edge = (zmax - zmin) > np.maximum(0.012, 0.03 * zz)
        u = sensor_noise(rng, "uniform", (H, W))
        p_inv, p_fly = 0.5 * noise.depth_holes, 0.25 * noise.depth_holes
        invalid |= edge & (u < p_inv)
        fly = edge & (u >= p_inv) & (u < p_inv + p_fly) & valid
        if fly.any():
            w = rng.random(int(fly.sum()), dtype=np.float32)
            hi = np.minimum(zmax[fly], 5.0)
            d_mm[fly] = 1000.0 * (zmin[fly] * (1 - w) + hi * w)
        invalid |= sensor_noise(rng, "uniform", (H, W))[::-1] < 0.0015 * noise.depth_holes
    vis = np.zeros(0, bool)
    uv = np.zeros((0, 2))
    if markers is not None:
        sat, vis, uv = _draw_marker_blobs(ir, sensor, R, T, markers, frag)
        invalid |= sat  # the depth engine rejects saturated IR
    depth = np.where(invalid, 0, np.clip(np.rint(d_mm), 0, 65535)).astype(np.uint16)
    return depth, np.rint(ir).astype(np.uint16), vis, uv


def marker_visibility(sensor: SensorModel, R: np.ndarray, T: np.ndarray, markers: MarkerState,
                      occluder: Fragments | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which lit markers a sensor sees: (visible (N,) bool, distorted pixel
    centres (N, 2), camera Z (N,) metres). A marker is visible when it is lit,
    in front of the sensor and inside the image, within the LEDs' beam
    (150 deg) and not behind the hand at its centre pixel."""
    H, W = sensor.size
    R = np.asarray(R)
    p = markers.positions @ R.T + np.asarray(T)
    z = p[:, 2]
    uv = np.full((len(p), 2), np.nan)
    front = z > 0.02
    if front.any():
        uv[front] = sensor.project(p[front])[1]
    centre = -R.T @ np.asarray(T)
    to_cam = centre[None, :] - markers.positions
    cos_beam = -to_cam[:, 2] / np.linalg.norm(to_cam, axis=1)  # LED axis: -z (up)
    vis = markers.lit & front & (cos_beam > np.cos(np.deg2rad(MARKER_BEAM_HALF_ANGLE_DEG)))
    inside = np.zeros(len(p), bool)
    inside[front] = (uv[front, 0] >= 0) & (uv[front, 0] <= W - 1) & (uv[front, 1] >= 0) & (uv[front, 1] <= H - 1)
    vis &= inside
    if occluder is not None:
        for i in np.flatnonzero(vis):
            r, c = int(round(uv[i, 1])), int(round(uv[i, 0]))
            if occluder.depth[r, c] < z[i] - 0.001:
                vis[i] = False
    return vis, uv, z


def _draw_marker_blobs(ir: np.ndarray, sensor: SensorModel, R, T, markers: MarkerState,
                       occluder: Fragments | None, sigma_px: float = 0.8, peak: float = 14.0) -> np.ndarray:
    """Draw visible markers into `ir` (H, W) float in place as saturated
    Gaussian blobs (saturated core ~3-4 px wide); pixels where the hand is in
    front of the marker keep the hand. Returns the saturated pixels (H, W) bool."""
    H, W = ir.shape
    sat = np.zeros((H, W), bool)
    vis, uv, z = marker_visibility(sensor, R, T, markers, occluder)
    rad = int(np.ceil(4 * sigma_px))
    for i in np.flatnonzero(vis):
        u, v = uv[i]
        c0, r0 = int(np.floor(u)) - rad, int(np.floor(v)) - rad
        c1, r1 = c0 + 2 * rad + 1, r0 + 2 * rad + 1
        c0c, r0c, c1c, r1c = max(c0, 0), max(r0, 0), min(c1, W), min(r1, H)
        yy, xx = np.mgrid[r0c:r1c, c0c:c1c]
        g = IR_SATURATION * np.minimum(1.0, peak * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma_px ** 2)))
        if occluder is not None:
            g = np.where(occluder.depth[r0c:r1c, c0c:c1c] < z[i] - 0.001, 0.0, g)
        win = ir[r0c:r1c, c0c:c1c]
        np.maximum(win, g, out=win)
        sat[r0c:r1c, c0c:c1c] |= g >= IR_SATURATION - 0.5
    return sat, vis, uv


__all__ = [
    "SLEEVE_ALBEDO", "SLEEVE_IR_ALBEDO", "AMBIENT", "Background", "LIGHTS", "MarkerState", "MeshLayer", "NoiseParams", "ShadowMaps", "hand_shadow_maps",
    "marker_visibility", "rasterize_mesh", "render_color", "render_depth_ir", "scene_background",
]
