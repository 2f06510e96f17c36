"""Tiny data for the learn tests.

- `RandomPressureDataset`: random images with pressure maps, for the
  mechanics of training (resume, checkpoints, metrics); nothing in it can be
  learned to a useful degree.
- `DiskPressureDataset` and `TiltedHandDataset`: tiny *learnable* datasets
  whose pressure is a deterministic function of the model's input, for the
  tests that training actually learns (tests/learn/test_learning.py).
- `store`: the simulated tiny session's ground-truth workspace (one annotated
  sequence), built once per test session.
"""

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

SEQ = "p_001_index_press_high_right"
"""The annotated sequence of `store`."""


class RandomPressureDataset(Dataset):
    """`n` samples: "image" (3, H, W) in [0, 1] and "pressure" (H, W) kPa,
    a blob of pressure whose position follows the image's brightest pixel.
    Sample i is a function of i; a random horizontal flip drawn from torch's
    global RNG exercises the RNG restore of a resumed training."""

    def __init__(self, n: int = 8, size: tuple[int, int] = (32, 32), augment: bool = True) -> None:
        self.n, self.size, self.augment = n, size, augment

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(1000 + i)
        h, w = self.size
        image = torch.rand(3, h, w, generator=g) * 0.3
        cy, cx = int(torch.randint(4, h - 4, (1,), generator=g)), int(torch.randint(4, w - 4, (1,), generator=g))
        image[:, cy, cx] = 1.0
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        peak = float(torch.rand((), generator=g)) * 60.0
        pressure = peak * torch.exp(-((ys - cy) ** 2 + (xs - cx) ** 2) / 8.0)
        if self.augment and torch.rand(()) < 0.5:
            image, pressure = image.flip(-1), pressure.flip(-1)
        return {"image": image, "pressure": pressure.float()}


class DiskPressureDataset(Dataset):
    """`n` crops for an image-pressure model (PressureVisionNet), learnable:
    "image" (3, S, S) in [0, 1] is dim noise (< 0.4) with one bright disk
    (>= 0.6, radius 3-7 px, anywhere), "pressure" (S, S) kPa is
    `DISK_PRESSURE_KPA` inside the disk and 0 elsewhere: a function of the
    image that a segmentation network learns in tens of steps.

    Sample i is a function of `first + i` only, so `first` picks disjoint
    (held-out) samples."""

    DISK_PRESSURE_KPA = 20.0
    """Pressure under the disk, kPa (force class 6, 16-32 kPa: contact)."""

    def __init__(self, n: int, first: int = 0, size: int = 32) -> None:
        self.n, self.first, self.size = n, first, size

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(5000 + self.first + i)
        s = self.size
        image = torch.rand(3, s, s, generator=g) * 0.4
        r = 3.0 + 4.0 * float(torch.rand((), generator=g))
        cy, cx = (torch.rand(2, generator=g) * (s - 2 * r) + r).tolist()
        ys, xs = torch.meshgrid(torch.arange(s) + 0.5, torch.arange(s) + 0.5, indexing="ij")
        disk = (ys - cy) ** 2 + (xs - cx) ** 2 <= r * r
        image[:, disk] = 0.6 + image[:, disk]
        return {"image": image, "pressure": torch.where(disk, self.DISK_PRESSURE_KPA, 0.0)}


class TiltedHandDataset(Dataset):
    """`n` samples for PressureFormer (hand-projected pressure), learnable:
    the "hand" is a flat 12 x 12 cm sheet whose vertex i sits at its UV
    coordinate (x = (u - 0.5) 12 cm, z = (v - 0.5) 12 cm), tilted by a random
    rotation about x and z (up to +-0.6 rad) and placed 45 cm in front of the
    camera: "vertices" (778, 3) metres. The vertices more than 1.5 cm below
    the sheet's centre (camera y > centre + 1.5 cm: y points down) press with
    `CONTACT_PRESSURE_KPA`; "uv_pressure" (S, S) kPa is that per-vertex
    pressure scattered onto the UV map with the model's own `UVScatter`. So
    the UV pressure is a function of the vertices (which part of the hand is
    lowest), learnable in tens of steps. "image" (3, 32, 32) is noise: this
    task is about the vertex branch.

    Sample i is a function of `first + i` only (held-out samples: another
    `first`)."""

    CONTACT_PRESSURE_KPA = 20.0
    """Pressure of a pressing vertex, kPa."""

    def __init__(self, n: int, layout, uv_size: int, first: int = 0) -> None:
        from egopressure.hand.uv import UVScatter

        uv = np.asarray(layout.uv_coords, np.float64)
        if len(uv) != layout.num_vertices:
            raise ValueError("TiltedHandDataset: needs a layout with one uv per vertex (synthetic_uv_layout)")
        self.n, self.first = n, first
        self.scatter = UVScatter(layout, uv_size)
        self.sheet = np.stack([(uv[:, 0] - 0.5) * 0.12, np.zeros(len(uv)), (uv[:, 1] - 0.5) * 0.12], 1)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        from scipy.spatial.transform import Rotation

        rng = np.random.default_rng(7000 + self.first + i)
        rotvec = rng.uniform(-0.6, 0.6, 3) * np.array([1.0, 0.0, 1.0])
        local = self.sheet @ Rotation.from_rotvec(rotvec).as_matrix().T
        pressing = local[:, 1] > 0.015
        per_vertex = torch.from_numpy(np.where(pressing, self.CONTACT_PRESSURE_KPA, 0.0)).float()
        with torch.no_grad():
            uv_pressure = self.scatter(per_vertex[None, :, None])[0, 0]
        return {"image": torch.from_numpy(rng.random((3, 32, 32), np.float32)),
                "vertices": torch.from_numpy(local + [0.0, 0.0, 0.45]).float(), "uv_pressure": uv_pressure}


@pytest.fixture
def random_pressure_dataset():
    return RandomPressureDataset


@pytest.fixture(scope="session")
def store(sim_session_dir):
    """(Workspace, AnnotatedSequence): the ground-truth annotation of `SEQ` of the
    tiny simulated session (real ingest, sync and tracking; simulator shape)."""
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import annotated_sequences
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws, sequences=[SEQ])
    return Workspace(ws), annotated_sequences(ws, [SEQ])[0]
