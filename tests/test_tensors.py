"""numpy -> batched torch conversion (``idnrefine.tensors``)."""

import numpy as np
import pytest
import torch

from idnrefine.tensors import map_tensor, matrix_tensor


def test_a_3x3_depth_map_stays_a_map():
    # shape guessing used to turn tiny maps into matrices
    d = np.arange(9, dtype=np.float64).reshape(3, 3)
    t = map_tensor(d, dtype=torch.float64)
    assert t.shape == (1, 1, 3, 3) and torch.equal(t[0, 0], torch.from_numpy(d))


def test_channels_last_map_becomes_channels_first():
    n = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    t = map_tensor(n)
    assert t.shape == (1, 3, 4, 5) and t.dtype == torch.float32
    assert torch.equal(t[0, :, 2, 3], torch.from_numpy(n[2, 3]))


def test_matrix_and_wrong_ranks():
    assert matrix_tensor(np.eye(4)).shape == (1, 4, 4)
    with pytest.raises(ValueError, match="map"):
        map_tensor(np.zeros(5))
    with pytest.raises(ValueError, match="matrix"):
        matrix_tensor(np.zeros((2, 3, 3)))
