"""The virtual pressure render R_vfs (paper, "Virtual Render for Contact and
Pressure"): an orthographic camera under the pad, looking up, whose image is
the Sensel grid (105 x 185 cells, `egopressure.render.OrthographicPadCamera`).

The hand's pressure UV map T_P (B, 1, S, S) is sampled at the surface the
camera sees (the hand's lowest, pad-facing side: back faces culled, nearest
height wins) and compared with the measured grid; the rendered height above
the pad R_D is pulled to the pad plane (Z_v2p = 0) on the contact cells.

`supersample` renders each cell as f x f sub-pixels and averages them, so a
cell holds the mean pressure over its area (what the sensel measures) and
every texel under a cell receives gradient, not only the one at its centre.
Per cell:

- pressure (B, 105, 185): mean of T_P over the sub-pixels (0 where uncovered);
- height (B, 105, 185) metres: mean height over the covered sub-pixels
  (0 where none is covered);
- coverage (B, 105, 185) in [0, 1]: covered fraction.

`bake_pad_pressure` goes the other way: every texel's surface point
(`UVScatter`'s tables, shared with the learn side's UV baking) is dropped onto
the grid; where it lies on the lowest surface (within `tol_m` of the rendered
height) it takes the measured pressure (bilinear), elsewhere 0. The shape
stage starts T_P from that bake and refines it through the render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from egopressure.hand.uv import UVLayout, UVScatter
from egopressure.render import DepthShader, MeshRasterizer, OrthographicPadCamera, RasterSettings, TextureShader
from egopressure.render.fragments import Fragments
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, PAD_HEIGHT_M, PAD_WIDTH_M


class SupersampledPadCamera(OrthographicPadCamera):
    """`OrthographicPadCamera` at `factor` x the grid resolution: raster
    (x, y) = factor x grid (col, row); image (105 f, 185 f); depth -z_world."""

    def __init__(self, factor: int = 1, znear: float = -math.inf) -> None:
        super().__init__(znear)
        if int(factor) < 1:
            raise ValueError(f"SupersampledPadCamera: factor must be >= 1, got {factor}")
        self.factor = int(factor)
        self.image_size = (GRID_ROWS * self.factor, GRID_COLS * self.factor)

    def project(self, verts: Tensor) -> tuple[Tensor, Tensor]:
        xy, depth = super().project(verts)
        return xy * self.factor, depth


@dataclass(frozen=True)
class PadRender:
    """One virtual render of B frames (see the module docstring): pressure
    (B, 105, 185) in the texture's unit, height (B, 105, 185) metres,
    coverage (B, 105, 185) in [0, 1]."""

    pressure: Tensor
    height: Tensor
    coverage: Tensor

    @property
    def covered(self) -> Tensor:
        """(B, 105, 185) bool: some sub-pixel of the cell is drawn."""
        return self.coverage > 0


class VirtualPressureRenderer:
    """R_vfs for one hand topology: faces (F, 3), uv (Nuv, 2), uv_faces (F, 3)."""

    def __init__(self, faces: Tensor, uv: Tensor, uv_faces: Tensor, supersample: int = 2) -> None:
        self.faces = torch.as_tensor(faces).long()
        self.uv, self.uv_faces = torch.as_tensor(uv), torch.as_tensor(uv_faces).long()
        self.camera = SupersampledPadCamera(supersample)
        self.factor = self.camera.factor
        self.rasterizer = MeshRasterizer(RasterSettings(faces_per_pixel=1, cull_backfaces=True, check_inputs=False))
        self._tex = TextureShader(self.uv, self.uv_faces, mode="hard")
        self._depth = DepthShader(mode="hard", background=0.0)
        self._scatter: dict[int, UVScatter] = {}

    def fragments(self, verts: Tensor) -> Fragments:
        """Rasterize verts (B, V, 3) world metres into the (super-sampled) pad image."""
        return self.rasterizer(verts, self.faces.to(verts.device), self.camera)

    def shade(self, frags: Fragments, texture: Tensor) -> PadRender:
        """texture (B or 1, 1, S, S) -> `PadRender` per grid cell."""
        f = self.factor
        p = self._tex(frags, self.faces, texture=texture, uv=self.uv.to(texture))[:, 0, ..., 0]  # (B, H f, W f)
        h = self._depth(frags, self.faces)[:, 0]
        cov = (frags.inside & frags.valid).any(-1)[:, 0].to(p.dtype)
        pool = lambda x: F.avg_pool2d(x[:, None], f)[:, 0] if f > 1 else x  # noqa: E731
        c = pool(cov)
        height = torch.where(c > 0, pool(h * cov) / c.clamp_min(1e-12), torch.zeros_like(c))
        return PadRender(pool(p), height, c)

    def render(self, verts: Tensor, texture: Tensor) -> PadRender:
        """verts (B, V, 3) world metres, texture (B or 1, 1, S, S) -> `PadRender`."""
        return self.shade(self.fragments(verts), texture)

    def scatter(self, size: int, device) -> UVScatter:
        if size not in self._scatter:
            layout = UVLayout(self.uv.cpu().numpy(), self.uv_faces.cpu().numpy(), self.faces.cpu().numpy(),
                              int(self.faces.max()) + 1)
            self._scatter[size] = UVScatter(layout, size)
        return self._scatter[size].to(device)

    @torch.no_grad()
    def bake_pad_pressure(self, pressure: Tensor, verts: Tensor, size: int = 224, tol_m: float = 0.003) -> Tensor:
        """Measured pressure (B, 105, 185) -> UV map (B, size, size) in the same
        unit, through the lowest surface of verts (B, V, 3) (see the module
        docstring); texels not on it get 0."""
        frags = self.fragments(verts)
        h = self._depth(frags, self.faces)[:, 0]  # (B, H f, W f)
        cov = (frags.inside & frags.valid).any(-1)[:, 0]
        sc = self.scatter(size, verts.device)
        pts = (verts[:, sc.texel_vertices] * sc.texel_weights[None, ..., None].to(verts)).sum(2)  # (B, S*S, 3)
        col = (pts[..., 0] + PAD_WIDTH_M / 2) * (GRID_COLS / PAD_WIDTH_M)  # grid corner units
        row = (pts[..., 1] + PAD_HEIGHT_M / 2) * (GRID_ROWS / PAD_HEIGHT_M)
        f = self.factor
        hh, ww = h.shape[-2:]
        ci = (col * f).floor().long().clamp(0, ww - 1)
        ri = (row * f).floor().long().clamp(0, hh - 1)
        idx = ri * ww + ci
        inside = (col >= 0) & (col < GRID_COLS) & (row >= 0) & (row < GRID_ROWS)
        h_at = torch.gather(h.flatten(1), 1, idx)
        c_at = torch.gather(cov.flatten(1), 1, idx)
        lowest = inside & c_at & ((-pts[..., 2] - h_at).abs() <= tol_m) & sc.valid_texels.flatten()[None]
        # grid_sample with align_corners=False: -1 / +1 are the grid's outer corners
        grid = torch.stack([col / GRID_COLS * 2 - 1, row / GRID_ROWS * 2 - 1], -1)[:, None]
        val = F.grid_sample(pressure[:, None].to(verts), grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)[:, 0, 0]
        return torch.where(lowest, val, torch.zeros_like(val)).reshape(len(verts), size, size)


def pressure_reprojection_metrics(rendered_kpa: np.ndarray, measured_kpa: np.ndarray,
                                  contact_kpa: float = 1.0) -> dict[str, np.ndarray]:
    """Per-frame agreement of the rendered and measured pad pressure, both
    (T, 105, 185) kPa: "mae_kpa" mean absolute error over all cells;
    "contact_iou" IoU of the cells above `contact_kpa` (NaN where neither
    has contact); "volumetric_iou" sum(min) / sum(max) (NaN where both are
    empty); "correlation" Pearson r over the cells (NaN if either is
    constant). Each (T,)."""
    r = np.nan_to_num(np.asarray(rendered_kpa, np.float64)).reshape(len(rendered_kpa), -1)
    m = np.nan_to_num(np.asarray(measured_kpa, np.float64)).reshape(len(measured_kpa), -1)
    cr, cm = r > contact_kpa, m > contact_kpa
    inter, union = (cr & cm).sum(1), (cr | cm).sum(1)
    mn, mx = np.minimum(np.maximum(r, 0), np.maximum(m, 0)).sum(1), np.maximum(np.maximum(r, 0), np.maximum(m, 0)).sum(1)
    rc, mc = r - r.mean(1, keepdims=True), m - m.mean(1, keepdims=True)
    den = np.sqrt((rc ** 2).sum(1) * (mc ** 2).sum(1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "mae_kpa": np.abs(r - m).mean(1),
            "contact_iou": np.where(union > 0, inter / np.maximum(union, 1), np.nan),
            "volumetric_iou": np.where(mx > 0, mn / np.where(mx > 0, mx, 1.0), np.nan),
            "correlation": np.where(den > 1e-12, (rc * mc).sum(1) / np.where(den > 1e-12, den, 1.0), np.nan),
        }


__all__ = ["PadRender", "SupersampledPadCamera", "VirtualPressureRenderer", "pressure_reprojection_metrics"]
