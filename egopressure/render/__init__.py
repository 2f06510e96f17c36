"""Differentiable rendering for the fitting stages, in pure torch (CPU and CUDA).

Split like PyTorch3D: a rasterizer turns meshes and cameras into `Fragments`
(per pixel: K faces, the covering ones nearest first, with barycentrics,
depth and signed edge distance), shaders turn fragments into images, and a
`Renderer` runs one rasterization for several shaders. Units: world metres (origin at the pad centre, pad plane
z = 0, +z down through the pad, the hand at z < 0), depth in metres, image
distances in pixels.

Cameras (`cameras.py`)
    PinholeCameras(K, R, T, image_size, znear=0.01)
        OpenCV pinhole without distortion: K (N, 3, 3) or (B, N, 3, 3) pixels,
        R (..., 3, 3), T (..., 3) metres with P_cam = R P_world + T,
        image_size (H, W). Leading dims (N,) are shared by all frames, (B, N)
        give a camera per (frame, view) (hand-centred crops).
    OrthographicPadCamera()
        The virtual camera under the pad; its 105 x 185 image is the Sensel
        grid (cell (r, c) centre = grid_to_pad_xy(c + 0.5, r + 0.5)); depth is
        -z_world (0 at contact, > 0 above the pad).
    opencv_to_raster(uv) / raster_to_opencv(xy)
        The one conversion between OpenCV pixels (centres at integers) and the
        rasterizer's coordinates (centres at + 0.5).

Rasterization (`rasterize.py`, `face_setup.py`, `face_selection.py`, `brute_force.py`, `fragments.py`)
    RasterSettings(faces_per_pixel=1, blur_sigma=0.0, blur_eps=1e-4,
                   tile_size=8, cull_backfaces=False, znear=None,
                   max_pairs_per_chunk=2**20, ...)
        blur_sigma is in pixels^2; 0 rasterizes hard.
    MeshRasterizer(settings)(verts (B, V, 3), faces (F, 3), cameras) -> Fragments
        Tile-binned; cost follows covered pixels. Faces behind or crossing the
        near plane and degenerate faces are culled.
    BruteForceMeshRasterizer(settings)
        The same over all pixels x faces: test oracle and speed baseline.
    Fragments: pix_to_face, zbuf, dists, inside (B, N, H, W, K),
        bary_coords (B, N, H, W, K, 3); -1 = empty slot.

Shaders (`shaders.py`, `texture.py`): shader(fragments, faces, **inputs)
    SoftSilhouetteShader(sigma=None, edge="softras"|"dibr")       (B, N, H, W)
        alpha = 1 - prod_k(1 - D_k); "softras": D = sigmoid(-dists / sigma);
        "dibr": D = 1 on covered pixels, exp(-d^2 / sigma) around them.
    HardSilhouetteShader()                                         (B, N, H, W)
    DepthShader(mode="hard"|"soft", background=0.0)                (B, N, H, W) metres
    FeatureShader(features (B|1, V, C), mode="hard"|"soft")        (B, N, H, W, C)
    TextureShader(uv (Nuv, 2), uv_faces (F, 3), texture (B|1, C, Ht, Wt))
        bilinear, differentiable w.r.t. texture and uv: the appearance texture
        (C = 3) and the 224 x 224 pressure UV map (C = 1), (B, N, H, W, C).
    sigma defaults to the rasterizer's blur_sigma. "hard" = the z-buffer
    (gradients through barycentrics); "soft" = front-to-back compositing with
    the DIB-R edge (covered pixels keep their z-buffer value).

Composition and depth culling (`renderer.py`, `obstacles.py`)
    Renderer(rasterizer, {"mask": ..., "depth": ...})(verts, faces, cameras,
             obstacle_depth=None, **{shader_name: kwargs}) -> dict of images
    render_obstacle_depth(boxes (M, 2, 3), cameras) -> (B|1, N, H, W), +inf = none
    depth_culling_mask(rendered_depth, obstacle_depth) -> 1[D_o > R_D]
    cull_fragments(fragments, obstacle_depth) -> Fragments in front of D_o

Example, a pose-optimization step over B frames x 7 views::

    cams = PinholeCameras(K, R, T, (256, 256))             # K (B, 7, 3, 3) crops
    renderer = Renderer(
        MeshRasterizer(RasterSettings(faces_per_pixel=4, blur_sigma=0.5)),
        {"mask": SoftSilhouetteShader(edge="dibr"), "depth": DepthShader(),
         "rgb": TextureShader(uv, uv_faces, texture)},
    )
    out = renderer(verts, faces, cams, obstacle_depth=d_o)  # out["mask"] (B, 7, 256, 256)

and the virtual pressure render::

    out = Renderer(MeshRasterizer(), {"pressure": TextureShader(uv, uv_faces),
                                      "depth": DepthShader()})(
        verts, faces, OrthographicPadCamera(), pressure={"texture": pressure_uv})

`debug.save_debug_render(name, image)` writes PNGs when
EGOPRESSURE_SAVE_RENDERS=<dir> is set (golden-image style debugging).
"""

from egopressure.render.brute_force import BruteForceMeshRasterizer
from egopressure.render.cameras import (
    OrthographicPadCamera,
    PinholeCameras,
    opencv_to_raster,
    raster_to_opencv,
)
from egopressure.render.face_setup import RasterSettings
from egopressure.render.fragments import Fragments
from egopressure.render.obstacles import box_mesh, cull_fragments, depth_culling_mask, render_obstacle_depth
from egopressure.render.rasterize import MeshRasterizer
from egopressure.render.renderer import Renderer
from egopressure.render.shaders import (
    DepthShader,
    FeatureShader,
    HardSilhouetteShader,
    SoftSilhouetteShader,
    TextureShader,
)
from egopressure.render.texture import sample_texture_bilinear

__all__ = [
    "BruteForceMeshRasterizer",
    "DepthShader",
    "FeatureShader",
    "Fragments",
    "HardSilhouetteShader",
    "MeshRasterizer",
    "OrthographicPadCamera",
    "PinholeCameras",
    "RasterSettings",
    "Renderer",
    "SoftSilhouetteShader",
    "TextureShader",
    "box_mesh",
    "cull_fragments",
    "depth_culling_mask",
    "opencv_to_raster",
    "raster_to_opencv",
    "render_obstacle_depth",
    "sample_texture_bilinear",
]
