"""The built-in init models (PyTorch): a small promptable segmenter and a small
hand pose regressor, sharing one convolutional backbone, and their ONNX
wrappers with the SAM / HaMeR interfaces.

`InitNet` takes a square hand crop at `CROP` x `CROP` (ImageNet-normalised
RGB) and computes:

- a U-Net backbone: full-resolution features `f0` (8 ch, stride 1) and
  decoder features `u1` (stride 2), `u2` (stride 4), bottleneck `e4` (stride 16);
- the image embedding (SAM's `image_embeddings`): `u1` and a space-to-depth of
  `f0`, (B, C_EMB, CROP / 2, CROP / 2);
- the prompt decoder: box, positive / negative point maps and the previous
  mask are rendered at embedding resolution from SAM-format point arrays,
  fused with the embedding, upsampled with the full-resolution features:
  mask logits at CROP x CROP and a predicted IoU;
- the pose head: 21 keypoint heatmaps at stride 4 with a soft-argmax
  (keypoints in normalised crop coordinates, [-0.5, 0.5]) and, from the
  bottleneck, MANO global orientation and 15 joint rotations (6-D rotation
  representation -> rotation matrices), betas (10) and the weak-perspective
  camera [s, tx, ty] (HaMeR's convention: s in normalised-crop units per metre
  / 2, i.e. tz = 2 f / (box_size * s)).

ONNX wrappers (`export_onnx`): `SegmenterEncoder` (image (1, 3, CROP, CROP)
SAM-normalised -> image_embeddings), `SegmenterDecoder` (the SAM decoder's
inputs and outputs), `PoseRegressor` (image (1, 3, 256, 256) ImageNet
normalised -> global_orient (1, 1, 3, 3), hand_pose (1, 15, 3, 3), betas (1,
10), pred_cam (1, 3), pred_keypoints_2d (1, 21, 2)); the regressor averages
2 x 2 pixels first, so its 256-pixel input is the backbone's CROP input.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

CROP = 128
"""Side of the backbone's input crop, pixels."""
REGRESSOR_INPUT = 256
"""Side of the pose regressor's input (HaMeR's 256 x 256)."""
LOG_S_MEAN = 2.2
"""Offset of log(s) of the weak-perspective camera (s ~ 9 for a hand at 0.5 m)."""


def cbr(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def space_to_depth(x: torch.Tensor, r: int = 2) -> torch.Tensor:
    """(B, C, H, W) -> (B, C r^2, H / r, W / r), channel c r^2 + i r + j (torch's
    pixel_unshuffle order), written with reshapes so the ONNX export keeps it."""
    B, C, H, W = x.shape
    return x.reshape(B, C, H // r, r, W // r, r).permute(0, 1, 3, 5, 2, 4).reshape(B, C * r * r, H // r, W // r)


def depth_to_space(x: torch.Tensor, r: int = 2) -> torch.Tensor:
    """Inverse of `space_to_depth` (torch's pixel_shuffle order)."""
    B, C, H, W = x.shape
    c = C // (r * r)
    return x.reshape(B, c, r, r, H, W).permute(0, 1, 4, 2, 5, 3).reshape(B, c, H * r, W * r)


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """6-D rotation representation (..., 6) -> rotation matrices (..., 3, 3) (Gram-Schmidt, columns)."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


class InitNet(nn.Module):
    """Backbone + prompt decoder + pose head (see the module docstring)."""

    def __init__(self, width: float = 1.0):
        super().__init__()
        c = [max(8, int(round(v * width))) for v in (8, 20, 40, 80, 112)]
        self.c = c
        self.f0 = cbr(3, c[0])
        self.e1 = nn.Sequential(cbr(c[0], c[1], stride=2), cbr(c[1], c[1]))
        self.e2 = nn.Sequential(cbr(c[1], c[2], stride=2), cbr(c[2], c[2]))
        self.e3 = nn.Sequential(cbr(c[2], c[3], stride=2), cbr(c[3], c[3]))
        self.e4 = nn.Sequential(cbr(c[3], c[4], stride=2), cbr(c[4], c[4]))
        self.u3 = nn.Sequential(cbr(c[4] + c[3], c[3], 1), cbr(c[3], c[3]))
        self.u2 = nn.Sequential(cbr(c[3] + c[2], c[2], 1), cbr(c[2], c[2]))
        self.u1 = nn.Sequential(cbr(c[2] + c[1], c[1], 1), cbr(c[1], c[1]))
        self.c_emb = c[1] + 4 * c[0]
        # Prompt decoder.
        self.p_fuse = nn.Sequential(cbr(self.c_emb + 4, c[1], 1), cbr(c[1], c[1]))
        self.p_out = nn.Sequential(nn.Conv2d(c[1] + c[0], 16, 1), nn.ReLU(inplace=True), nn.Conv2d(16, 1, 1))
        self.p_iou = nn.Sequential(nn.Linear(c[1], 32), nn.ReLU(inplace=True), nn.Linear(32, 1))
        # Pose head.
        self.k_heat = nn.Conv2d(c[2], 21, 1)
        self.g_feat = nn.Sequential(cbr(c[4], 192, 1), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.g_fc = nn.Sequential(nn.Linear(192 + 42, 256), nn.ReLU(inplace=True),
                                  nn.Linear(256, 6 + 15 * 6 + 10 + 3))
        with torch.no_grad():
            # Start from identity rotations and a typical camera.
            b = self.g_fc[-1].bias
            b.zero_()
            b[0:96].copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]).repeat(16))
            self.g_fc[-1].weight.mul_(0.1)

    # -- backbone -------------------------------------------------------------
    def backbone(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        f0 = self.f0(x)
        e1 = self.e1(f0)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        up = lambda t, ref: F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=False)
        u3 = self.u3(torch.cat([up(e4, e3), e3], 1))
        u2 = self.u2(torch.cat([up(u3, e2), e2], 1))
        u1 = self.u1(torch.cat([up(u2, e1), e1], 1))
        return {"f0": f0, "u1": u1, "u2": u2, "e4": e4}

    def embedding(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, C_EMB, CROP/2, CROP/2): u1 and space-to-depth(f0)."""
        return torch.cat([feats["u1"], space_to_depth(feats["f0"], 2)], 1)

    # -- prompt decoder ----------------------------------------------------------
    def prompt_maps(self, coords: torch.Tensor, labels: torch.Tensor, size: int, input_size: int) -> torch.Tensor:
        """SAM point arrays -> (B, 3, size, size) maps: inside-box (soft), positive
        and negative point Gaussians. `coords` (B, N, 2) in the input-size frame."""
        s = size / input_size
        xy = coords * s - 0.5  # map-pixel centres
        g = (torch.arange(size, dtype=coords.dtype, device=coords.device))
        gx, gy = g.view(1, 1, 1, size), g.view(1, 1, size, 1)
        px, py = xy[..., 0].unsqueeze(-1).unsqueeze(-1), xy[..., 1].unsqueeze(-1).unsqueeze(-1)
        is_tl, is_br = (labels == 2).to(coords.dtype), (labels == 3).to(coords.dtype)
        has_box = torch.clamp(is_tl.sum(1), max=1.0).view(-1, 1, 1)
        x0 = (xy[..., 0] * is_tl).sum(1).view(-1, 1, 1)
        y0 = (xy[..., 1] * is_tl).sum(1).view(-1, 1, 1)
        x1 = (xy[..., 0] * is_br).sum(1).view(-1, 1, 1)
        y1 = (xy[..., 1] * is_br).sum(1).view(-1, 1, 1)
        gx2, gy2 = g.view(1, 1, size), g.view(1, size, 1)
        inside = (torch.sigmoid((gx2 - x0) * 2) * torch.sigmoid((x1 - gx2) * 2) * torch.sigmoid((gy2 - y0) * 2)
                  * torch.sigmoid((y1 - gy2) * 2)) * has_box + (1 - has_box)
        d2 = (gx - px) ** 2 + (gy - py) ** 2  # (B, N, size, size)
        gauss = torch.exp(-d2 / (2 * (0.04 * size) ** 2))
        pos = (gauss * (labels == 1).to(coords.dtype).unsqueeze(-1).unsqueeze(-1)).amax(1)
        neg = (gauss * (labels == 0).to(coords.dtype).unsqueeze(-1).unsqueeze(-1)).amax(1)
        return torch.stack([inside, pos, neg], 1)

    def decode_mask(self, emb: torch.Tensor, coords: torch.Tensor, labels: torch.Tensor, mask_input: torch.Tensor,
                    has_mask_input: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask logits (B, 1, CROP, CROP) and predicted IoU (B, 1) for SAM-format prompts."""
        m = emb.shape[-1]
        f0 = depth_to_space(emb[:, self.c[1]:], 2)
        maps = self.prompt_maps(coords, labels, m, CROP)
        prev = mask_input * has_mask_input.view(-1, 1, 1, 1)
        prev = F.interpolate(prev, size=(m, m), mode="bilinear", align_corners=False)
        h = self.p_fuse(torch.cat([emb, maps, torch.tanh(prev / 4)], 1))
        iou = torch.sigmoid(self.p_iou(h.mean((2, 3))))
        hu = F.interpolate(h, scale_factor=2.0, mode="bilinear", align_corners=False)
        logits = self.p_out(torch.cat([hu, f0], 1))
        return logits, iou

    # -- pose head --------------------------------------------------------------------
    def pose(self, feats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """MANO parameters (rotation matrices), betas, weak-perspective camera, keypoints."""
        heat = self.k_heat(feats["u2"])  # (B, 21, h, w)
        B, K, h, w = heat.shape
        prob = torch.softmax(heat.flatten(2), -1).view(B, K, h, w)
        gx = (torch.arange(w, dtype=heat.dtype, device=heat.device) + 0.5) / w - 0.5
        gy = (torch.arange(h, dtype=heat.dtype, device=heat.device) + 0.5) / h - 0.5
        kx = (prob.sum(2) * gx).sum(-1)
        ky = (prob.sum(3) * gy).sum(-1)
        kp = torch.stack([kx, ky], -1)  # (B, 21, 2)
        g = self.g_fc(torch.cat([self.g_feat(feats["e4"]), kp.flatten(1)], 1))
        rot = rot6d_to_matrix(g[:, :96].view(B, 16, 6))
        cam = g[:, 106:109]
        s = torch.exp(cam[:, :1] + LOG_S_MEAN)
        return {"global_orient": rot[:, :1], "hand_pose": rot[:, 1:], "betas": g[:, 96:106],
                "pred_cam": torch.cat([s, cam[:, 1:]], 1), "pred_keypoints_2d": kp}

    def forward(self, x: torch.Tensor, coords: torch.Tensor, labels: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training forward: crop (B, 3, CROP, CROP) ImageNet-normalised and prompts."""
        feats = self.backbone(x)
        emb = self.embedding(feats)
        m = emb.shape[-1]
        B = x.shape[0]
        logits, iou = self.decode_mask(emb, coords, labels, x.new_zeros(B, 1, m, m), x.new_zeros(B))
        out = self.pose(feats)
        out.update(mask_logits=logits, iou=iou)
        return out


# -- ONNX wrappers ----------------------------------------------------------------------

_IMNET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
_IMNET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
_SAM_MEAN = torch.tensor([123.675, 116.28, 103.53]).view(1, 3, 1, 1)
_SAM_STD = torch.tensor([58.395, 57.12, 57.375]).view(1, 3, 1, 1)


class SegmenterEncoder(nn.Module):
    """image (1, 3, CROP, CROP) SAM-normalised -> image_embeddings."""

    def __init__(self, net: InitNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # SAM's normalisation is ImageNet's on 0..255 values: the same tensor up to the constants.
        x = ((image * _SAM_STD + _SAM_MEAN) / 255.0 - _IMNET_MEAN) / _IMNET_STD
        return self.net.embedding(self.net.backbone(x))


class SegmenterDecoder(nn.Module):
    """The SAM decoder interface on the built-in prompt decoder."""

    def __init__(self, net: InitNet):
        super().__init__()
        self.net = net

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        logits, iou = self.net.decode_mask(image_embeddings, point_coords, point_labels, mask_input, has_mask_input)
        low = F.interpolate(logits, size=mask_input.shape[-2:], mode="bilinear", align_corners=False)
        # SAM's postprocessing: drop the padding of the resized frame, resize to the original size.
        long_side = torch.maximum(orig_im_size[0], orig_im_size[1])
        scale = CROP / long_side
        ph = torch.floor(orig_im_size[0] * scale + 0.5).to(torch.int64)
        pw = torch.floor(orig_im_size[1] * scale + 0.5).to(torch.int64)
        masks = logits[..., :ph, :pw]
        size = orig_im_size.to(torch.int64)
        masks = F.interpolate(masks, size=(size[0], size[1]), mode="bilinear", align_corners=False)
        return masks, iou, low


class PoseRegressor(nn.Module):
    """HaMeR interface: image (1, 3, 256, 256) ImageNet-normalised -> MANO params, camera, keypoints."""

    def __init__(self, net: InitNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor):
        x = F.avg_pool2d(image, REGRESSOR_INPUT // CROP)
        o = self.net.pose(self.net.backbone(x))
        return o["global_orient"], o["hand_pose"], o["betas"], o["pred_cam"], o["pred_keypoints_2d"]


REGRESSOR_OUTPUTS = ("global_orient", "hand_pose", "betas", "pred_cam", "pred_keypoints_2d")
DECODER_INPUTS = ("image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
                  "orig_im_size")
DECODER_OUTPUTS = ("masks", "iou_predictions", "low_res_masks")


def export_onnx(net: InitNet, out_dir, opset: int = 17) -> dict[str, str]:
    """Write segmenter_encoder.onnx, segmenter_decoder.onnx, pose_regressor.onnx
    into `out_dir`; returns name -> path."""
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    paths = {}
    with torch.no_grad():
        enc = SegmenterEncoder(net).eval()
        x = torch.zeros(1, 3, CROP, CROP)
        p = out / "segmenter_encoder.onnx"
        torch.onnx.export(enc, (x,), str(p), input_names=["image"], output_names=["image_embeddings"],
                          opset_version=opset, dynamo=False)
        paths["segmenter_encoder"] = str(p)
        emb = enc(x)
        dec = SegmenterDecoder(net).eval()
        m = emb.shape[-1]
        args = (emb, torch.zeros(1, 3, 2), torch.tensor([[1.0, 2.0, 3.0]]), torch.zeros(1, 1, m, m), torch.zeros(1),
                torch.tensor([150.0, 150.0]))
        p = out / "segmenter_decoder.onnx"
        torch.onnx.export(dec, args, str(p), input_names=list(DECODER_INPUTS), output_names=list(DECODER_OUTPUTS),
                          dynamic_axes={"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"},
                                        "masks": {2: "height", 3: "width"}},
                          opset_version=opset, dynamo=False)
        paths["segmenter_decoder"] = str(p)
        reg = PoseRegressor(net).eval()
        p = out / "pose_regressor.onnx"
        torch.onnx.export(reg, (torch.zeros(1, 3, REGRESSOR_INPUT, REGRESSOR_INPUT),), str(p), input_names=["image"],
                          output_names=list(REGRESSOR_OUTPUTS), opset_version=opset, dynamo=False)
        paths["pose_regressor"] = str(p)
    return paths


__all__ = ["CROP", "DECODER_INPUTS", "DECODER_OUTPUTS", "InitNet", "PoseRegressor", "REGRESSOR_INPUT",
           "REGRESSOR_OUTPUTS", "SegmenterDecoder", "SegmenterEncoder", "export_onnx", "rot6d_to_matrix"]
