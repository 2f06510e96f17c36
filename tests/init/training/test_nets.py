import numpy as np
import onnxruntime as ort
import torch

from egopressure.init.training.nets import (CROP, PoseRegressor, SegmenterDecoder, SegmenterEncoder, rot6d_to_matrix)


def _sess(p):
    return ort.InferenceSession(p, providers=["CPUExecutionProvider"])


def test_onnx_matches_pytorch(tiny_net, tiny_onnx):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 3, CROP, CROP)).astype(np.float32)
    with torch.no_grad():
        emb_t = SegmenterEncoder(tiny_net).eval()(torch.as_tensor(x)).numpy()
    emb_o = _sess(tiny_onnx["segmenter_encoder"]).run(None, {"image": x})[0]
    np.testing.assert_allclose(emb_o, emb_t, rtol=1e-4, atol=1e-4 * np.abs(emb_t).max())
    m = emb_t.shape[-1]
    for n_pts, size in ((3, (150.0, 150.0)), (1, (97.0, 131.0))):
        coords = rng.uniform(0, CROP, (1, n_pts, 2)).astype(np.float32)
        labels = np.array([[1.0, 2.0, 3.0][:n_pts]], np.float32) if n_pts == 3 else np.array([[-1.0]], np.float32)
        feeds = {"image_embeddings": emb_t, "point_coords": coords, "point_labels": labels,
                 "mask_input": rng.normal(size=(1, 1, m, m)).astype(np.float32),
                 "has_mask_input": np.ones(1, np.float32), "orig_im_size": np.array(size, np.float32)}
        o = _sess(tiny_onnx["segmenter_decoder"]).run(None, feeds)
        with torch.no_grad():
            t = SegmenterDecoder(tiny_net).eval()(*[torch.as_tensor(v) for v in feeds.values()])
        assert o[0].shape == (1, 1, int(size[0]), int(size[1]))
        for a, b in zip(o, t):
            np.testing.assert_allclose(a, b.numpy(), rtol=1e-4, atol=1e-4)
    x256 = rng.normal(size=(1, 3, 256, 256)).astype(np.float32)
    o = _sess(tiny_onnx["pose_regressor"]).run(None, {"image": x256})
    with torch.no_grad():
        t = PoseRegressor(tiny_net).eval()(torch.as_tensor(x256))
    shapes = [(1, 1, 3, 3), (1, 15, 3, 3), (1, 10), (1, 3), (1, 21, 2)]
    for a, b, s in zip(o, t, shapes):
        assert a.shape == s
        np.testing.assert_allclose(a, b.numpy(), rtol=1e-4, atol=1e-5)


def test_rot6d_gives_rotations():
    R = rot6d_to_matrix(torch.randn(50, 6))
    eye = torch.eye(3).expand(50, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(50), atol=1e-5, rtol=0)


def test_prompt_maps_encode_box_and_points(tiny_net):
    coords = torch.tensor([[[32.0, 64.0], [16.0, 16.0], [112.0, 96.0]]])
    labels = torch.tensor([[1.0, 2.0, 3.0]])
    maps = tiny_net.prompt_maps(coords, labels, 64, 128)[0]
    inside, pos, neg = maps
    assert inside[24, 32] > 0.99 and inside[2, 2] < 0.01 and inside[60, 60] < 0.01
    assert np.unravel_index(int(pos.argmax()), pos.shape) in ((31, 15), (31, 16), (32, 15), (32, 16))
    assert float(neg.max()) == 0.0
    # Padding only: no box -> "inside" everywhere, no points.
    m2 = tiny_net.prompt_maps(torch.zeros(1, 1, 2), torch.tensor([[-1.0]]), 64, 128)[0]
    assert float(m2[0].min()) == 1.0 and float(m2[1].max()) == 0.0
