"""`Renderer`: one rasterization, several shaders."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from egopressure.render.cameras import Cameras
from egopressure.render.fragments import Fragments
from egopressure.render.obstacles import cull_fragments
from egopressure.render.shaders import Shader


class Renderer:
    """Compose a rasterizer with named shaders, so that mask, depth and
    features come from the same `Fragments`.

    `Renderer(rasterizer, {"mask": SoftSilhouetteShader(), "depth": DepthShader()})
    (verts (B, V, 3), faces (F, 3), cameras, obstacle_depth=None, **inputs)`
    returns {"mask": (B, N, H, W), "depth": (B, N, H, W)}.

    inputs: per-shader keyword arguments keyed by the shader's name, e.g.
    `rgb={"texture": tex}` for a `TextureShader` named "rgb".
    obstacle_depth: (B or 1, N, H, W) metres, the pre-rendered depth of the
    scene obstacles (`render_obstacle_depth`); fragments at or behind it are
    removed before shading (paper, supplementary "Depth Culling").
    """

    def __init__(self, rasterizer, shaders: Mapping[str, Shader]) -> None:
        if not shaders:
            raise ValueError("Renderer needs at least one shader")
        self.rasterizer = rasterizer
        self.shaders = dict(shaders)

    def shade(self, fragments: Fragments, faces: Tensor, **inputs) -> dict[str, Tensor]:
        """Run every shader on already rasterized `fragments`."""
        unknown = set(inputs) - set(self.shaders)
        if unknown:
            raise ValueError(f"Renderer: inputs for unknown shader(s) {sorted(unknown)}; shaders are "
                             f"{sorted(self.shaders)}")
        return {name: shader(fragments, faces, **inputs.get(name, {})) for name, shader in self.shaders.items()}

    def __call__(self, verts: Tensor, faces: Tensor, cameras: Cameras, *, obstacle_depth: Tensor | None = None,
                 **inputs) -> dict[str, Tensor]:
        fragments = self.rasterizer(verts, faces, cameras)
        if obstacle_depth is not None:
            fragments = cull_fragments(fragments, obstacle_depth)
        return self.shade(fragments, faces, **inputs)
