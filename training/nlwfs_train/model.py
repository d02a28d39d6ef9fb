"""The reconstructor CNN of Landman & Haffert 2020, section 3.2, and its BatchNorm-folded form.

Trained network (``ReconstructorCNN``), input ``(B, 2, n, n)`` normalised differences (x, y)::

    conv1 3x3, 2->32,  stride 1, pad 1 -> BatchNorm -> ReLU
    conv2 3x3, 32->32, stride 1, pad 1 -> BatchNorm -> ReLU
    conv3 3x3, 32->32, stride 2, pad 1 -> BatchNorm -> ReLU     (n -> h = (n + 1) // 2)
    conv4 3x3, 32->32, stride 1, pad 1 -> BatchNorm -> ReLU
    conv5 3x3, 32->32, stride 1, pad 1 -> BatchNorm -> ReLU
    conv6 1x1, 32->4,  stride 1, pad 0 -> [BatchNorm, only if head_batchnorm] -> ReLU
    flatten (C, H, W order: index c*h*h + y*h + x) -> fc: 4*h*h -> M (linear output)

Parameter-count choice: at paper size (n = 64, M = 848) this is 3,512,308 trainable parameters
without a BatchNorm after the 1x1 convolution (the default) and 3,512,316 with one. The paper's
text says "after each convolutional layer we apply a batch normalization layer and the ReLU
activation", but it also states the total, 3,512,308, which (Keras counts gamma and beta of a
BatchNorm as trainable) is only reached without the 1x1 layer's BatchNorm. The stated number is
the one unambiguous figure, so the default follows it; the ReLU after the 1x1 convolution is kept
(the text asks for it, it costs no parameters, and without it conv6 would merely factor the fc
layer). ``head_batchnorm=True`` gives the other reading. The quick preset (n = 32, M = 216) gives
259,452; the 259,296 of the quick-preset notes is a variant with bias-free convolutions and a
BatchNorm after all six (259,452 + 8 - 164).

Folded network (exported, ``FoldedCNN``): the same six convolutions, each with a bias and
followed by ReLU, then fc; BatchNorm (eval-mode running statistics) is folded into the
convolution weights and biases.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = [
    "CHANNELS",
    "CONV_LAYERS",
    "HEAD_CHANNELS",
    "FoldedCNN",
    "ReconstructorCNN",
    "architecture",
    "count_parameters",
    "expected_parameters",
    "fold_batchnorm",
]

CHANNELS = 32
HEAD_CHANNELS = 4
# (name, kernel, stride, padding, out_channels); in_channels follow from the previous layer.
CONV_LAYERS: tuple[tuple[str, int, int, int, int], ...] = (
    ("conv1", 3, 1, 1, CHANNELS),
    ("conv2", 3, 1, 1, CHANNELS),
    ("conv3", 3, 2, 1, CHANNELS),
    ("conv4", 3, 1, 1, CHANNELS),
    ("conv5", 3, 1, 1, CHANNELS),
    ("conv6", 1, 1, 0, HEAD_CHANNELS),
)
IN_CHANNELS = 2
BN_EPS = 1e-5
BN_MOMENTUM = 0.1


def _out_size(n: int, kernel: int, stride: int, padding: int) -> int:
    return (n + 2 * padding - kernel) // stride + 1


def feature_size(n: int) -> int:
    """Spatial size after the convolutions (``(n + 1) // 2``)."""
    for _, k, s, p, _ in CONV_LAYERS:
        n = _out_size(n, k, s, p)
    return n


def expected_parameters(n: int, num_modes: int, head_batchnorm: bool = False) -> int:
    """Trainable parameters of ``ReconstructorCNN(n, num_modes, head_batchnorm)`` (BatchNorm:
    gamma and beta; running statistics are buffers)."""
    total, cin = 0, IN_CHANNELS
    for i, (_, k, _, _, cout) in enumerate(CONV_LAYERS):
        total += cin * cout * k * k + cout
        if i < len(CONV_LAYERS) - 1 or head_batchnorm:
            total += 2 * cout
        cin = cout
    h = feature_size(n)
    return total + cin * h * h * num_modes + num_modes


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class ReconstructorCNN(nn.Module):
    """The trainable network; module names (conv1..conv6, bn1..bn6, fc) are the export names."""

    def __init__(
        self,
        n: int,
        num_modes: int,
        head_batchnorm: bool = False,
        seed: int | None = 0,
    ) -> None:
        super().__init__()
        if n < 2 or num_modes < 1:
            raise ValueError(f"need n >= 2 and num_modes >= 1, got n={n}, num_modes={num_modes}")
        self.n = int(n)
        self.num_modes = int(num_modes)
        self.head_batchnorm = bool(head_batchnorm)
        cin = IN_CHANNELS
        for i, (name, k, s, p, cout) in enumerate(CONV_LAYERS):
            setattr(self, name, nn.Conv2d(cin, cout, k, stride=s, padding=p, bias=True))
            has_bn = i < len(CONV_LAYERS) - 1 or head_batchnorm
            bn = nn.BatchNorm2d(cout, eps=BN_EPS, momentum=BN_MOMENTUM) if has_bn else None
            setattr(self, f"bn{i + 1}", bn)
            cin = cout
        self.h = feature_size(n)
        self.fc = nn.Linear(cin * self.h * self.h, num_modes)
        self.reset_parameters(seed)
        # channels_last (NHWC) is 2x faster for these convolutions on CPU (oneDNN); the
        # arithmetic is the same network, and flatten still follows the logical (C, H, W) order.
        self.to(memory_format=torch.channels_last)

    def reset_parameters(self, seed: int | None = 0) -> None:
        """Glorot-uniform weights and zero biases (the Keras defaults the paper used), drawn from
        a ``torch.Generator`` seeded by ``seed`` (``None``: the global torch RNG)."""
        g = None
        if seed is not None:
            g = torch.Generator().manual_seed(int(seed))
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Linear):
                nn.init.xavier_uniform_(m.weight, generator=g)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                m.reset_parameters()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        for i, (name, *_rest) in enumerate(CONV_LAYERS):
            x = getattr(self, name)(x)
            bn = getattr(self, f"bn{i + 1}")
            if bn is not None:
                x = bn(x)
            x = torch.relu(x)
        return self.fc(torch.flatten(x, 1))


def fold_batchnorm(model: ReconstructorCNN) -> dict[str, np.ndarray]:
    """Float32 tensors of the folded network (eval-mode BatchNorm folded into the convolutions):
    ``convK.weight`` (out, in, k, k), ``convK.bias`` (out,), ``fc.weight`` (M, 4*h*h),
    ``fc.bias`` (M,). Folding is done in float64."""
    out: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for i, (name, *_rest) in enumerate(CONV_LAYERS):
            conv: nn.Conv2d = getattr(model, name)
            w = conv.weight.detach().double()
            b = conv.bias.detach().double()
            bn: nn.BatchNorm2d | None = getattr(model, f"bn{i + 1}")
            if bn is not None:
                scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
                w = w * scale[:, None, None, None]
                b = (b - bn.running_mean.double()) * scale + bn.bias.double()
            out[f"{name}.weight"] = np.ascontiguousarray(w.numpy(), dtype=np.float32)
            out[f"{name}.bias"] = np.ascontiguousarray(b.numpy(), dtype=np.float32)
        out["fc.weight"] = np.ascontiguousarray(model.fc.weight.detach().numpy(), np.float32)
        out["fc.bias"] = np.ascontiguousarray(model.fc.bias.detach().numpy(), np.float32)
    return out


def architecture(n: int, num_modes: int, head_batchnorm: bool = False) -> dict[str, Any]:
    """JSON-able description of the folded network (stored in the export's metadata)."""
    layers: list[dict[str, Any]] = []
    cin, size = IN_CHANNELS, n
    for name, k, s, p, cout in CONV_LAYERS:
        size = _out_size(size, k, s, p)
        layers.append(
            {
                "name": name,
                "type": "conv2d",
                "in_channels": cin,
                "out_channels": cout,
                "kernel": [k, k],
                "stride": [s, s],
                "padding": [p, p, p, p],
                "output_shape": [cout, size, size],
                "activation": "relu",
            }
        )
        cin = cout
    layers.append({"name": "flatten", "type": "flatten", "order": "CHW", "output": cin * size**2})
    layers.append(
        {
            "name": "fc",
            "type": "linear",
            "in_features": cin * size * size,
            "out_features": num_modes,
            "activation": None,
        }
    )
    return {
        "family": "landman-haffert-2020-cnn",
        "input_shape": [IN_CHANNELS, n, n],
        "input_layout": "NCHW float32, channel 0 = x, channel 1 = y normalised differences",
        "layers": layers,
        "padding_convention": "zeros; [top, bottom, left, right]",
        "weight_layout": {
            "conv": "[out, in, kh, kw] row-major; "
            "y[o,Y,X] = b[o] + sum w[o,i,ky,kx] * x[i, s*Y+ky-p, s*X+kx-p] (zero outside)",
            "fc": "[out, in] row-major; y = W x + b, x flattened in (C, H, W) order",
        },
        "batchnorm_folded": True,
        "trained_with_head_batchnorm": bool(head_batchnorm),
        "trainable_parameters_unfolded": expected_parameters(n, num_modes, head_batchnorm),
    }


class FoldedCNN(nn.Module):
    """The exported network (no BatchNorm) rebuilt from its tensors; used for the ONNX export,
    calibration and checks."""

    def __init__(self, tensors: Mapping[str, np.ndarray | torch.Tensor]) -> None:
        super().__init__()
        cin = IN_CHANNELS
        for name, k, s, p, cout in CONV_LAYERS:
            conv = nn.Conv2d(cin, cout, k, stride=s, padding=p, bias=True)
            setattr(self, name, conv)
            cin = cout
        w = torch.as_tensor(np.asarray(tensors["fc.weight"]))
        self.fc = nn.Linear(w.shape[1], w.shape[0])
        state = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in tensors.items()}
        self.load_state_dict(state, strict=True)
        self.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for name, *_rest in CONV_LAYERS:
            x = torch.relu(getattr(self, name)(x))
        return self.fc(torch.flatten(x, 1))

    def activations(self, x: torch.Tensor) -> list[tuple[str, torch.Tensor]]:
        """``[("input", x), ("conv1", relu1), ..., ("conv6", relu6), ("fc", out)]``."""
        acts = [("input", x)]
        for name, *_rest in CONV_LAYERS:
            x = torch.relu(getattr(self, name)(x))
            acts.append((name, x))
        acts.append(("fc", self.fc(torch.flatten(x, 1))))
        return acts
