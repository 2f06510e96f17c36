"""Rendering of one trigger pulse for every camera that recorded it: the unit
of work of the simulator's process pool.

A `FrameJob` carries what the frame needs (the deformed hand, the sleeve, the
head-mounted camera's pose, the markers' state, which cameras recorded this
exposure); a `RenderContext` holds what every frame shares (calibration,
sensor sampling maps, the planar scene and the static cameras' backgrounds,
built once per worker process). Every random draw comes from a Generator
seeded by (seed, sequence, camera, trigger), so the output does not depend on
the number of workers or the order in which frames are rendered.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, RigCalibration
from egopressure.synth.imaging import (
    SLEEVE_ALBEDO, SLEEVE_IR_ALBEDO, Background, MarkerState, MeshLayer, NoiseParams, hand_shadow_maps,
    render_color, render_depth_ir, scene_background,
)
from egopressure.synth.raster import vertex_normals
from egopressure.synth.rig import SensorModel, world_to_depth_rt
from egopressure.synth.scene import PlanarScene


@dataclass(frozen=True)
class FrameJob:
    """One trigger pulse of one sequence.

    - `seq_index`, `trigger_index`: identify the frame (and seed its noise);
    - `texture`: the pad overlay of this participant;
    - `hand_vertices` (778, 3), `hand_faces` (1538, 3): the deformed hand, world metres;
    - `hand_albedo` (778, 3) linear RGB, `hand_ir_albedo` (778,);
    - `sleeve_vertices` (S, 3), `sleeve_faces` (Fs, 3): the forearm sleeve (may be empty);
    - `ego_world_to_color` (4, 4) metres: the head-mounted camera's pose;
    - `markers_lit`: the markers' state at this exposure;
    - `cameras`: tokens of the cameras that recorded this exposure.
    """

    seq_index: int
    trigger_index: int
    texture: str
    hand_vertices: np.ndarray
    hand_faces: np.ndarray
    hand_albedo: np.ndarray
    hand_ir_albedo: np.ndarray
    sleeve_vertices: np.ndarray
    sleeve_faces: np.ndarray
    ego_world_to_color: np.ndarray
    markers_lit: bool
    cameras: tuple[str, ...]


@dataclass(frozen=True)
class CameraFrame:
    """What one camera delivered for one exposure: JPEG bytes, depth (Hd, Wd)
    uint16 mm, IR (Hd, Wd) uint16; and ground truth: the hand mask packed
    along rows (`np.packbits(mask, axis=1)`, (H, ceil(W / 8)) uint8), which
    markers the IR image shows (N,) bool and where (N, 2) IR pixels."""

    jpeg: bytes
    depth_mm: np.ndarray
    ir: np.ndarray
    mask_packed: np.ndarray
    markers_visible: np.ndarray
    markers_uv: np.ndarray


@dataclass
class RenderContext:
    """Per-process state shared by all frames (built lazily, cached)."""

    calibration: RigCalibration
    marker_positions: np.ndarray
    seed: int
    noise: NoiseParams = field(default_factory=NoiseParams)
    jpeg_quality: int = 90
    scene_seed: int = 0
    _sensors: dict = field(default_factory=dict)
    _scenes: dict = field(default_factory=dict)
    _backgrounds: dict = field(default_factory=dict)

    def sensor(self, token: str, which: str) -> SensorModel:
        key = (token, which)
        if key not in self._sensors:
            cam = self.calibration[token]
            self._sensors[key] = SensorModel.build(cam.color if which == "color" else cam.depth)
        return self._sensors[key]

    def scene(self, texture: str) -> PlanarScene:
        if texture not in self._scenes:
            self._scenes[texture] = PlanarScene(texture, self.scene_seed)
        return self._scenes[texture]

    def background(self, texture: str, token: str, which: str, R: np.ndarray, T: np.ndarray) -> Background:
        """The planar scene seen by a sensor; cached for static cameras."""
        if token == EGO_TOKEN:
            return scene_background(self.scene(texture), self.sensor(token, which), R, T)
        key = (texture, token, which)
        if key not in self._backgrounds:
            self._backgrounds[key] = scene_background(self.scene(texture), self.sensor(token, which), R, T)
        return self._backgrounds[key]

    def poses(self, token: str, ego_world_to_color: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray],
                                                                        tuple[np.ndarray, np.ndarray]]:
        """((R, T) world -> colour, (R, T) world -> depth) of a camera at this frame."""
        cam = self.calibration[token]
        w2c = ego_world_to_color if token == EGO_TOKEN else cam.world_to_color
        return (w2c[:3, :3], w2c[:3, 3]), world_to_depth_rt(cam, w2c)


def frame_rng(seed: int, seq_index: int, token: str, trigger_index: int, stream: int) -> np.random.Generator:
    """The Generator of one (sequence, camera, trigger, stream) - independent of scheduling."""
    return np.random.default_rng([int(seed), 0xF2A, int(seq_index), CAMERA_TOKENS.index(token), int(trigger_index),
                                  int(stream)])


def mesh_layer(job: FrameJob) -> MeshLayer:
    """The hand and the sleeve as one mesh (hand faces first)."""
    V = len(job.hand_vertices)
    hn = vertex_normals(job.hand_vertices, job.hand_faces)
    if len(job.sleeve_vertices):
        sn = vertex_normals(job.sleeve_vertices, job.sleeve_faces)
        verts = np.concatenate([job.hand_vertices, job.sleeve_vertices])
        faces = np.concatenate([job.hand_faces, job.sleeve_faces + V])
        normals = np.concatenate([hn, sn])
        albedo = np.concatenate([job.hand_albedo, np.tile(SLEEVE_ALBEDO, (len(job.sleeve_vertices), 1))])
        ir = np.concatenate([job.hand_ir_albedo, np.full(len(job.sleeve_vertices), SLEEVE_IR_ALBEDO)])
    else:
        verts, faces, normals, albedo, ir = job.hand_vertices, job.hand_faces, hn, job.hand_albedo, job.hand_ir_albedo
    is_hand = np.zeros(len(faces), bool)
    is_hand[:len(job.hand_faces)] = True
    # The sleeve closes the wrist opening: every face may then be back-face culled.
    cull = np.full(len(faces), len(job.sleeve_vertices) > 0)
    return MeshLayer(verts, faces, normals, albedo, ir, is_hand, cull=cull)


def render_frame(ctx: RenderContext, job: FrameJob) -> dict[str, CameraFrame]:
    """Render every camera of `job`: token -> CameraFrame."""
    mesh = mesh_layer(job)
    shadows = hand_shadow_maps(mesh.verts, mesh.faces)
    markers = MarkerState(ctx.marker_positions, np.full(len(ctx.marker_positions), bool(job.markers_lit)))
    out = {}
    for token in job.cameras:
        (Rc, Tc), (Rd, Td) = ctx.poses(token, job.ego_world_to_color)
        sc, sd = ctx.sensor(token, "color"), ctx.sensor(token, "depth")
        bgc = ctx.background(job.texture, token, "color", Rc, Tc)
        bgd = ctx.background(job.texture, token, "depth", Rd, Td)
        rgb, mask = render_color(sc, Rc, Tc, bgc, mesh, shadows, markers,
                                 frame_rng(ctx.seed, job.seq_index, token, job.trigger_index, 0), ctx.noise)
        depth, ir, mvis, muv = render_depth_ir(sd, Rd, Td, bgd, mesh, markers,
                                    frame_rng(ctx.seed, job.seq_index, token, job.trigger_index, 1), ctx.noise)
        ok, buf = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, int(ctx.jpeg_quality)])
        if not ok:
            raise RuntimeError(f"camera {token!r}: JPEG encoding failed at trigger {job.trigger_index}")
        out[token] = CameraFrame(buf.tobytes(), depth, ir, np.packbits(mask, axis=1), mvis, muv.astype(np.float32))
    return out


# -- process-pool entry points (this module imports neither torch nor the hand model) --------

_WORKER_CTX: RenderContext | None = None


def init_render_worker(ctx: RenderContext) -> None:
    """Initializer of a rendering process: keep `ctx`, one OpenCV thread."""
    global _WORKER_CTX
    cv2.setNumThreads(1)
    _WORKER_CTX = ctx


def render_chunk(jobs: list[FrameJob]) -> list[dict[str, CameraFrame]]:
    """Render consecutive frames in a worker initialised by `init_render_worker`."""
    if _WORKER_CTX is None:
        raise RuntimeError("render worker not initialised (init_render_worker)")
    return [render_frame(_WORKER_CTX, j) for j in jobs]


__all__ = ["CameraFrame", "FrameJob", "RenderContext", "frame_rng", "init_render_worker", "mesh_layer",
           "render_chunk", "render_frame"]
