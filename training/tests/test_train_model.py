"""Architecture: parameter counts, shapes, deterministic initialisation."""

from __future__ import annotations

import json

import pytest
import torch
from nlwfs_train.model import (
    ReconstructorCNN,
    architecture,
    count_parameters,
    expected_parameters,
    feature_size,
)


def test_parameter_count_paper_size():
    # The paper states 3,512,308: no BatchNorm after the 1x1 convolution (the default).
    model = ReconstructorCNN(64, 848)
    assert count_parameters(model) == 3_512_308
    assert expected_parameters(64, 848) == 3_512_308
    # The other reading of "after each convolutional layer ... batch normalization".
    assert count_parameters(ReconstructorCNN(64, 848, head_batchnorm=True)) == 3_512_316
    assert model.fc.weight.shape == (848, 4 * 32 * 32)


def test_parameter_count_quick_preset():
    # 259,296 in the quick-preset notes = bias-free convolutions + BatchNorm after all six.
    assert count_parameters(ReconstructorCNN(32, 216)) == 259_452
    assert 259_452 - 5 * 32 - 4 + 8 == 259_296


@pytest.mark.parametrize("n", [8, 9, 32])
def test_forward_shapes(n):
    model = ReconstructorCNN(n, 16).eval()
    out = model(torch.zeros(3, 2, n, n))
    assert out.shape == (3, 16)
    h = (n + 1) // 2
    assert feature_size(n) == h
    arch = architecture(n, 16)
    json.dumps(arch)
    convs = [layer for layer in arch["layers"] if layer["type"] == "conv2d"]
    assert [c["stride"][0] for c in convs] == [1, 1, 2, 1, 1, 1]
    assert convs[-1]["output_shape"] == [4, h, h]
    assert arch["layers"][-1]["in_features"] == 4 * h * h


def test_init_is_deterministic_by_seed():
    a, b, c = (
        ReconstructorCNN(8, 16, seed=3),
        ReconstructorCNN(8, 16, seed=3),
        ReconstructorCNN(8, 16, seed=4),
    )
    for (k, va), vb, vc in zip(
        a.state_dict().items(), b.state_dict().values(), c.state_dict().values(), strict=True
    ):
        assert torch.equal(va, vb), k
        if k.endswith("weight") and k.startswith(("conv", "fc")):
            assert not torch.equal(va, vc), k
