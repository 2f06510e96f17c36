"""Tiny synthetic data for the learn tests: random images with pressure maps
(the real datasets over the store come later)."""

import pytest
import torch
from torch.utils.data import Dataset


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


@pytest.fixture
def random_pressure_dataset():
    return RandomPressureDataset
