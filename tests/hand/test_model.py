"""egopressure.hand.model: the HandModel container, validation, mirroring."""

import numpy as np
import pytest
import torch

from egopressure.hand.model import HandModel, mirror_axis_angle
from egopressure.hand.synthetic import synthetic_hand


def test_arrays_are_read_only_copies():
    model = synthetic_hand("right")
    with pytest.raises(ValueError):
        model.v_template[0, 0] = 1.0
    with pytest.raises(AttributeError):
        model.side = "left"  # frozen
    assert model.v_template.dtype == np.float64 and model.faces.dtype == np.int64


@pytest.mark.parametrize(
    "field, bad",
    [("v_template", np.zeros((778, 2))), ("posedirs", np.zeros((778, 3, 134))), ("weights", np.zeros((778, 15))),
     ("hands_components", np.zeros((45, 44))), ("tip_vertex_ids", np.array([0, 1, 2])),
     ("faces", np.full((1538, 3), 900))],
)
def test_validation_names_the_bad_field(field, bad):
    model = synthetic_hand("right")
    with pytest.raises(ValueError, match=field):
        model.replace(**{field: bad})


def test_side_is_checked():
    with pytest.raises(ValueError, match="side"):
        synthetic_hand("right").replace(side="middle")
    with pytest.raises(ValueError, match="side"):
        synthetic_hand("up")


def test_mirror_axis_angle_is_an_involution_and_conjugates_rotations():
    rng = np.random.default_rng(0)
    pose = rng.normal(size=(4, 48))
    np.testing.assert_array_equal(mirror_axis_angle(mirror_axis_angle(pose)), pose)
    t = torch.as_tensor(pose)
    torch.testing.assert_close(mirror_axis_angle(t), torch.as_tensor(mirror_axis_angle(pose)))
    from scipy.spatial.transform import Rotation

    m = np.diag([-1.0, 1.0, 1.0])
    aa = pose[0, :3]
    np.testing.assert_allclose(Rotation.from_rotvec(mirror_axis_angle(aa)).as_matrix(),
                               m @ Rotation.from_rotvec(aa).as_matrix() @ m, atol=1e-12)
    with pytest.raises(ValueError, match="multiple of 3"):
        mirror_axis_angle(np.zeros(4))


def test_mirrored_twice_is_the_original_and_kintree_table():
    model = synthetic_hand("right")
    back = model.mirrored().mirrored()
    assert back.side == "right"
    for name in ("v_template", "shapedirs", "posedirs", "faces", "hands_components", "hands_mean", "uv_faces"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    kt = model.kintree_table
    assert kt.shape == (2, 16) and kt[0, 0] == 2**32 - 1 and np.all(kt[1] == np.arange(16))
    assert isinstance(model, HandModel) and model.num_betas == 10
