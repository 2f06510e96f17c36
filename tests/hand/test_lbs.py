"""egopressure.hand.lbs: the torch MANO forward against smplx, shapes, gradients, errors."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from egopressure.hand import anatomy
from egopressure.hand.lbs import HandLayer, batch_rodrigues
from egopressure.hand.mano_io import save_mano_pickle
from egopressure.hand.mesh import vertex_normals
from egopressure.hand.pca import pca_to_articulation
from egopressure.hand.synthetic import synthetic_hand

F64 = torch.float64


def _random_inputs(rng, batch, pose_scale=0.6):
    betas = torch.as_tensor(rng.normal(size=(batch, 10)) * 1.5, dtype=F64)
    pose = torch.as_tensor(rng.normal(size=(batch, 48)) * pose_scale, dtype=F64)
    transl = torch.as_tensor(rng.normal(size=(batch, 3)) * 0.1, dtype=F64)
    return betas, pose, transl


@pytest.mark.parametrize("side", ["right", "left"])
def test_forward_matches_smplx_on_the_written_pickle(tmp_path, side):
    smplx = pytest.importorskip("smplx")
    # smplx casts the pickle's arrays to float32; give both sides the same numbers.
    model = synthetic_hand(side).astype(np.float32)
    save_mano_pickle(model, tmp_path)
    ref = smplx.MANO(model_path=str(tmp_path), is_rhand=side == "right", use_pca=False, flat_hand_mean=True,
                     dtype=F64, batch_size=6)
    betas, pose, transl = _random_inputs(np.random.default_rng(1), 6)
    want = ref(betas=betas, global_orient=pose[:, :3], hand_pose=pose[:, 3:], transl=transl)
    got = HandLayer(model)(betas, pose, transl=transl)
    # smplx's Rodrigues adds 1e-8 to the axis-angle; everything else is identical.
    np.testing.assert_allclose(got.vertices.numpy(), want.vertices.numpy(), rtol=0, atol=1e-8)
    np.testing.assert_allclose(got.joints.numpy(), want.joints.numpy(), rtol=0, atol=1e-8)


def test_rest_pose_is_the_template():
    model = synthetic_hand("right")
    out = HandLayer(model)(torch.zeros(1, 10, dtype=F64), torch.zeros(1, 48, dtype=F64))
    np.testing.assert_allclose(out.vertices[0].numpy(), model.v_template, atol=1e-12)
    np.testing.assert_allclose(out.joints[0].numpy(), model.J_regressor @ model.v_template, atol=1e-12)


def test_global_orient_rotates_about_the_wrist_joint():
    model = synthetic_hand("right")
    layer = HandLayer(model)
    aa = np.array([0.3, -1.1, 0.5])
    pose = torch.zeros(1, 48, dtype=F64)
    pose[0, :3] = torch.as_tensor(aa)
    out = layer(torch.zeros(1, 10, dtype=F64), pose)
    j0 = model.rest_joints()[0]
    want = (model.v_template - j0) @ Rotation.from_rotvec(aa).as_matrix().T + j0
    np.testing.assert_allclose(out.vertices[0].numpy(), want, atol=1e-12)


def test_pca_pose_equals_the_expanded_full_pose():
    model = synthetic_hand("right")
    layer = HandLayer(model)
    rng = np.random.default_rng(2)
    betas = torch.as_tensor(rng.normal(size=(3, 10)), dtype=F64)
    orient = torch.as_tensor(rng.normal(size=(3, 3)), dtype=F64)
    coeffs = torch.as_tensor(rng.normal(size=(3, 25)) * 0.5, dtype=F64)
    a = layer(betas, global_orient=orient, pca=coeffs)
    full = torch.cat([orient, pca_to_articulation(coeffs, model.hands_components)], dim=1)
    b = layer(betas, full)
    torch.testing.assert_close(a.vertices, b.vertices)
    torch.testing.assert_close(a.full_pose, full)


def test_translation_displacement_normals_and_keypoints():
    model = synthetic_hand("right")
    layer = HandLayer(model)
    rng = np.random.default_rng(3)
    betas, pose, transl = _random_inputs(rng, 2)
    disp = torch.as_tensor(rng.normal(size=(2, 778)) * 0.002, dtype=F64)
    bare = layer(betas, pose)
    out = layer(betas, pose, transl=transl, displacement=disp)
    normals = vertex_normals(bare.vertices, layer.faces)
    torch.testing.assert_close(out.normals, normals)
    torch.testing.assert_close(out.normals.norm(dim=-1), torch.ones(2, 778, dtype=F64))
    torch.testing.assert_close(out.vertices, bare.vertices + transl[:, None] + disp[..., None] * normals)
    torch.testing.assert_close(out.joints, bare.joints + transl[:, None])
    # (B, 778, 1) displacement is accepted too.
    torch.testing.assert_close(layer(betas, pose, transl=transl, displacement=disp[..., None]).vertices, out.vertices)
    kp = out.keypoints
    assert kp.shape == (2, 21, 3)
    torch.testing.assert_close(kp[:, [4, 8, 12, 16, 20]], out.vertices[:, np.array(model.tip_vertex_ids)])
    torch.testing.assert_close(kp[:, 0], out.joints[:, 0])
    torch.testing.assert_close(kp[:, 1:4], out.joints[:, 13:16])  # thumb CMC, MCP, IP
    torch.testing.assert_close(kp[:, 17:20], out.joints[:, 7:10])  # pinky
    assert anatomy.KEYPOINT_NAMES[13] == "ring1"
    torch.testing.assert_close(kp[:, 13], out.joints[:, 10])


def test_gradients_reach_every_input():
    model = synthetic_hand("right")
    layer = HandLayer(model)
    rng = np.random.default_rng(4)
    betas, pose, transl = _random_inputs(rng, 2)
    disp = torch.as_tensor(rng.normal(size=(2, 778)) * 1e-3, dtype=F64)
    inputs = [x.clone().requires_grad_(True) for x in (betas, pose, transl, disp)]
    probe = torch.as_tensor(rng.normal(size=(2, 778, 3)), dtype=F64)

    def f(b, p, t, d):
        return (layer(b, p, transl=t, displacement=d).vertices * probe).sum(dim=(1, 2))

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, fast_mode=True)
    f(*inputs).sum().backward()
    for x in inputs:
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_gradient_is_finite_at_the_flat_hand():
    layer = HandLayer(synthetic_hand("right"))
    pose = torch.zeros(1, 48, dtype=F64, requires_grad=True)
    layer(torch.zeros(1, 10, dtype=F64), pose).vertices.sum().backward()
    assert torch.isfinite(pose.grad).all()


def test_batch_rodrigues_matches_scipy_including_tiny_angles():
    rng = np.random.default_rng(5)
    aa = np.concatenate([rng.normal(size=(50, 3)) * 1.2, rng.normal(size=(5, 3)) * 1e-7, np.zeros((1, 3))])
    got = batch_rodrigues(torch.as_tensor(aa)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)


def test_dtype_follows_betas_and_float32_agrees_with_float64():
    layer = HandLayer(synthetic_hand("right"))
    betas, pose, transl = _random_inputs(np.random.default_rng(6), 2)
    out64 = layer(betas, pose, transl=transl)
    out32 = layer(betas.float(), pose.float(), transl=transl.float())
    assert out32.vertices.dtype == torch.float32 and out64.vertices.dtype == F64
    np.testing.assert_allclose(out32.vertices.numpy(), out64.vertices.numpy(), atol=2e-6)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda():
    layer = HandLayer(synthetic_hand("right"))
    betas, pose, transl = _random_inputs(np.random.default_rng(7), 4)
    cpu = layer(betas, pose, transl=transl)
    gpu = layer(betas.cuda(), pose.cuda(), transl=transl.cuda())
    assert gpu.vertices.is_cuda
    np.testing.assert_allclose(gpu.vertices.cpu().numpy(), cpu.vertices.numpy(), atol=1e-10)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(betas=torch.zeros(2, 9, dtype=F64), full_pose=torch.zeros(2, 48, dtype=F64)), "betas"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), full_pose=torch.zeros(2, 45, dtype=F64)), "full_pose"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), full_pose=torch.zeros(3, 48, dtype=F64)), "full_pose"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), full_pose=torch.zeros(2, 48, dtype=torch.float32)), "full_pose"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), full_pose=torch.zeros(2, 48, dtype=F64),
              transl=torch.zeros(2, 2, dtype=F64)), "transl"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), full_pose=torch.zeros(2, 48, dtype=F64),
              displacement=torch.zeros(2, 777, dtype=F64)), "displacement"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), global_orient=torch.zeros(2, 3, dtype=F64),
              pca=torch.zeros(2, 46, dtype=F64)), "pca"),
        (dict(betas=torch.zeros(2, 10, dtype=F64), global_orient=torch.zeros(2, 4, dtype=F64),
              pca=torch.zeros(2, 25, dtype=F64)), "global_orient"),
        (dict(betas=torch.zeros(2, 10, dtype=F64)), "full_pose"),
        (dict(betas=np.zeros((2, 10)), full_pose=torch.zeros(2, 48, dtype=F64)), "betas"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(kwargs, name):
    layer = HandLayer(synthetic_hand("right"))
    with pytest.raises(ValueError, match=name):
        layer(**kwargs)
