import numpy as np
import pytest
import torch

from egopressure.learn.force_classes import (
    FORCE_CLASS_EDGES_KPA,
    FORCE_CLASS_PRESSURE_KPA,
    NUM_FORCE_CLASSES,
    class_to_pressure,
    logits_to_pressure,
    pressure_to_class,
)


def test_tables():
    assert NUM_FORCE_CLASSES == 9
    assert FORCE_CLASS_EDGES_KPA == (0, 0.5, 1, 2, 4, 8, 16, 32, 64)
    assert FORCE_CLASS_PRESSURE_KPA == (0, 0.75, 1.5, 3, 6, 12, 24, 48, 80)


def test_edges_and_interiors():
    p = np.array([-1.0, 0.0, 0.49, 0.5, 0.99, 1.0, 1.9, 2.0, 3.9, 4.0, 8.0, 15.9, 16.0, 32.0, 63.9, 64.0, 500.0])
    expect = [0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 5, 5, 6, 7, 7, 8, 8]
    np.testing.assert_array_equal(pressure_to_class(p), expect)
    np.testing.assert_array_equal(pressure_to_class(torch.tensor(p)).numpy(), expect)
    assert pressure_to_class(torch.tensor(p)).dtype == torch.int64


def test_round_trip_class_pressure_class():
    k = np.arange(NUM_FORCE_CLASSES)
    np.testing.assert_array_equal(pressure_to_class(class_to_pressure(k)), k)
    kt = torch.arange(NUM_FORCE_CLASSES)
    assert torch.equal(pressure_to_class(class_to_pressure(kt)), kt)
    np.testing.assert_allclose(class_to_pressure(k), FORCE_CLASS_PRESSURE_KPA)


def test_quantization_is_idempotent_on_random_pressure():
    rng = np.random.default_rng(0)
    p = rng.exponential(10.0, size=(4, 16, 16))
    q = class_to_pressure(pressure_to_class(p))
    np.testing.assert_array_equal(class_to_pressure(pressure_to_class(q)), q)
    assert q.dtype == np.float32


def test_logits_argmax_and_expected():
    logits = torch.full((2, 9, 3, 4), -10.0)
    logits[:, 5] = 10.0
    assert torch.allclose(logits_to_pressure(logits), torch.full((2, 3, 4), 12.0))
    # equal logits for classes 2 and 4 -> expected pressure (1.5 + 6) / 2
    eq = torch.full((1, 9, 1, 1), -1e4)
    eq[:, 2] = eq[:, 4] = 0.0
    assert logits_to_pressure(eq, mode="expected").item() == pytest.approx(3.75)
    # expected mode is differentiable
    x = torch.randn(1, 9, 2, 2, requires_grad=True)
    logits_to_pressure(x, mode="expected").sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    # numpy in, numpy out
    assert isinstance(logits_to_pressure(logits.numpy()), np.ndarray)


def test_bad_input():
    with pytest.raises(ValueError, match="classes"):
        logits_to_pressure(torch.zeros(1, 8, 2, 2))
    with pytest.raises(ValueError, match="force_class"):
        class_to_pressure(np.array([9]))
    with pytest.raises(TypeError):
        class_to_pressure(np.array([1.0]))
    with pytest.raises(ValueError, match="NaN"):
        pressure_to_class(np.array([np.nan]))
