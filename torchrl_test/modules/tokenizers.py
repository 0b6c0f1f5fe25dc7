"""Per-modality tokenizers of the skill transformer: each maps one input to ``embed_dim`` features.

Every tokenizer reads a tensor with arbitrary leading dimensions (``[B, H, ...]`` for context
windows) followed by the modality's feature shape, and returns ``[..., embed_dim]``. The feature
shape is a constructor argument, inferred from the data by
:meth:`torchrl_test.modules.SkillTransformer.from_example`, never hard-coded.

Examples:
    >>> import torch
    >>> from torchrl_test.modules.tokenizers import TactileTokenizer
    >>> tok = TactileTokenizer((2, 4, 9, 7), embed_dim=32)
    >>> tok(torch.rand(3, 10, 2, 4, 9, 7)).shape
    torch.Size([3, 10, 32])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["VectorTokenizer", "TactileTokenizer", "PixelTokenizer", "check_feature_shape"]


def check_feature_shape(x: torch.Tensor, feature_shape: Sequence[int], name: str) -> None:
    """Raise a ``ValueError`` naming ``name`` if ``x`` does not end with ``feature_shape``."""
    feature_shape = tuple(feature_shape)
    n = len(feature_shape)
    if x.ndim < n or tuple(x.shape[x.ndim - n :]) != feature_shape:
        raise ValueError(
            f"{name}: expected a tensor ending with feature shape {feature_shape}, "
            f"got shape {tuple(x.shape)}"
        )


class VectorTokenizer(nn.Module):
    """A linear embedding of a flat feature vector (reward-to-go, proprioception, pose, action).

    Args:
        in_features: size of the last dimension of the input.
        embed_dim: token size.
        scale: the input is multiplied by this before the projection (e.g. ``1 / 100`` for
            returns-to-go of a few hundred).

    Examples:
        >>> import torch
        >>> VectorTokenizer(16, 8)(torch.zeros(2, 5, 16)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(self, in_features: int, embed_dim: int, *, scale: float = 1.0) -> None:
        super().__init__()
        self.in_features = int(in_features)
        self.scale = float(scale)
        self.proj = nn.Linear(self.in_features, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.proj.weight.dtype)
        if self.scale != 1.0:
            x = x * self.scale
        return self.proj(x)


class TactileTokenizer(nn.Module):
    """A small CNN over each gel pad's taxel grid, pads fused by a linear layer.

    The input has shape ``[..., pads, channels, rows, cols]`` (for the cell: 2 pads, channels
    depth / shear x / shear y / slip, 9 x 7 taxels). Both pads share the convolution weights; the
    per-pad features are concatenated so the token still knows which finger felt what.

    Args:
        in_shape: ``(pads, channels, rows, cols)``.
        embed_dim: token size.
        hidden_channels: width of the convolutions.

    Examples:
        >>> import torch
        >>> TactileTokenizer((2, 4, 9, 7), 16)(torch.rand(5, 2, 4, 9, 7)).shape
        torch.Size([5, 16])
    """

    def __init__(self, in_shape: Sequence[int], embed_dim: int, *, hidden_channels: int = 32) -> None:
        super().__init__()
        if len(in_shape) != 4:
            raise ValueError(f"tactile in_shape must be (pads, channels, rows, cols), got {tuple(in_shape)}")
        self.in_shape = tuple(int(s) for s in in_shape)
        pads, channels, rows, cols = self.in_shape
        # One strided convolution: on 9 x 7 grids a second layer doubles the latency for little gain.
        self.conv = nn.Sequential(nn.Conv2d(channels, hidden_channels, 3, stride=2, padding=1), nn.GELU())
        out_rows, out_cols = math.ceil(rows / 2), math.ceil(cols / 2)
        self.proj = nn.Linear(pads * hidden_channels * out_rows * out_cols, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_feature_shape(x, self.in_shape, "tactile")
        lead = x.shape[:-4]
        pads, channels, rows, cols = self.in_shape
        x = x.to(self.proj.weight.dtype).reshape(-1, channels, rows, cols)
        features = self.conv(x).reshape(*lead, -1)
        return self.proj(features)


class PixelTokenizer(nn.Module):
    """A small strided CNN over camera images ``[..., 3, h, w]`` (``uint8`` or float in [0, 1]).

    Args:
        in_shape: ``(channels, height, width)``.
        embed_dim: token size.
        hidden_channels: width of the convolutions.

    Examples:
        >>> import torch
        >>> tok = PixelTokenizer((3, 32, 32), 16)
        >>> tok(torch.zeros(2, 4, 3, 32, 32, dtype=torch.uint8)).shape
        torch.Size([2, 4, 16])
    """

    def __init__(self, in_shape: Sequence[int], embed_dim: int, *, hidden_channels: int = 16) -> None:
        super().__init__()
        if len(in_shape) != 3:
            raise ValueError(f"pixels in_shape must be (channels, height, width), got {tuple(in_shape)}")
        self.in_shape = tuple(int(s) for s in in_shape)
        channels = self.in_shape[0]
        self.conv = nn.Sequential(
            nn.Conv2d(channels, hidden_channels, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(hidden_channels, 2 * hidden_channels, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(2 * hidden_channels, 2 * hidden_channels, 3, stride=2, padding=1),
            nn.GELU(),
            nn.AdaptiveAvgPool2d(1),
        )
        self.proj = nn.Linear(2 * hidden_channels, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_feature_shape(x, self.in_shape, "pixels")
        lead = x.shape[:-3]
        if not torch.is_floating_point(x):
            x = x.to(self.proj.weight.dtype) / 255.0
        x = x.to(self.proj.weight.dtype).reshape(-1, *self.in_shape)
        return self.proj(self.conv(x).reshape(*lead, -1))
