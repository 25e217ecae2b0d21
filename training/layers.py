"""Layers shared by the volumetric networks (the CPN and VGN): faster CPU inference, same weights.

:class:`Conv3d` is ``torch.nn.Conv3d`` (same parameters, same state-dict keys, same results to
float rounding) that runs every CPU float32 inference call through oneDNN. PyTorch sends a
3-D convolution with a batch of one and a small ``N x C x X x Y`` to its unblocked reference
kernel (``slow_conv3d``), a heuristic made for 2-D: at batch one, which is every detection, that
is 2-4x slower than oneDNN on the CPN's first and middle layers. Training (gradients on) and
other devices take the stock path.
"""

from __future__ import annotations

import torch
from torch import nn

_ONEDNN = {"ok": torch.backends.mkldnn.is_available()}


class Conv3d(nn.Conv3d):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            _ONEDNN["ok"]
            and x.device.type == "cpu"
            and x.dtype == torch.float32
            and not torch.is_grad_enabled()
            and self.padding_mode == "zeros"
            and isinstance(self.padding, tuple)
        ):
            try:
                return torch.ops.aten.mkldnn_convolution(
                    x,
                    self.weight,
                    self.bias,
                    list(self.padding),
                    list(self.stride),
                    list(self.dilation),
                    self.groups,
                )
            except RuntimeError:  # a build without the operator: the stock path from now on
                _ONEDNN["ok"] = False
        return super().forward(x)


class GroupNorm(nn.GroupNorm):
    """``torch.nn.GroupNorm`` (same parameters and state-dict keys) that normalises a
    channels-last 3-D CPU input in the contiguous layout and hands it back channels-last.

    PyTorch's channels-last group norm on CPU is both slow (~15x at 4 channels) and imprecise:
    on the detection benchmark's 4 mm scene the CPN's pair probabilities through it differ from a
    float64 run of the same network by up to 0.009-0.018 (median 0.001; 7-13 of 5,866 pairs
    change side of 0.5), through the contiguous kernel by at most 3e-6. The two copies cost less
    than that kernel at few channels and little at many. Training and inference alike."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            x.dim() == 5
            and x.device.type == "cpu"
            and not x.is_contiguous()
            and x.is_contiguous(memory_format=torch.channels_last_3d)
        ):
            return super().forward(x.contiguous()).contiguous(memory_format=torch.channels_last_3d)
        return super().forward(x)
