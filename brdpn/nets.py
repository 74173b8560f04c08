"""Building blocks shared by the physics and belief nets: MLPs and input standardisation."""

from __future__ import annotations

import itertools

import torch
from torch import nn


class MLP(nn.Module):
    """Dense layers with ReLU between them; the last layer is linear.

    Optionally a LayerNorm on the output (GNS-style). ``layers[0]`` is the first
    ``nn.Linear`` so that callers can split its weight by input blocks.

    Shapes:
        (..., in_size) -> (..., sizes[-1])
    """

    def __init__(self, in_size: int, sizes: tuple[int, ...], layernorm: bool = False) -> None:
        super().__init__()
        if not sizes:
            raise ValueError("MLP sizes must not be empty")
        dims = (in_size, *sizes)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(dims))
        self.norm = nn.LayerNorm(sizes[-1]) if layernorm else None

    def forward(self, x: torch.Tensor, first: torch.Tensor | None = None) -> torch.Tensor:
        """Apply the MLP; ``first`` replaces the first layer's output (pre-activation).

        Shapes:
            x (..., in_size) (ignored when ``first`` is given), first (..., sizes[0])
            -> (..., sizes[-1])
        """
        h = self.layers[0](x) if first is None else first
        for layer in self.layers[1:]:
            h = layer(torch.relu(h))
        return h if self.norm is None else self.norm(h)

    def split_first(self, widths: tuple[int, ...]) -> tuple[torch.Tensor, ...]:
        """The first layer's weight split by input blocks (for block-wise matmuls).

        Shapes:
            -> tuple of (sizes[0], w) for w in widths
        """
        return torch.split(self.layers[0].weight, list(widths), dim=1)


class InputNorm(nn.Module):
    """Fixed affine standardisation ``(x - mean) / std`` with statistics set from data.

    Identity until ``fit`` is called (mean 0, std 1), so released weights load unchanged.

    Shapes:
        (..., F) -> (..., F)
    """

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    @torch.no_grad()
    def fit(
        self,
        x: torch.Tensor,
        min_std: float = 0.05,
        keep: torch.Tensor | None = None,
        isotropic: bool = False,
    ) -> None:
        """Set mean and std from samples; columns in ``keep`` (bool (F,)) stay unnormalised.

        Inputs are already scaled to O(1) by the multiply-only scaler, so ``min_std`` is an
        absolute floor. ``isotropic``: zero mean and one shared std for all columns (for
        vector targets, which keeps the net's outputs free of a preferred direction).

        Shapes:
            x (M, F), keep (F,) bool or None
        """
        if x.dim() != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"x must be (M, {self.mean.shape[0]}), got {tuple(x.shape)}")
        mean = x.mean(0)
        std = x.std(0)
        if isotropic:
            mean = torch.zeros_like(mean)
            std = torch.full_like(std, float(x.square().mean().sqrt()))
        std = std.clamp(min=min_std)
        if keep is not None:
            mean = torch.where(keep, torch.zeros_like(mean), mean)
            std = torch.where(keep, torch.ones_like(std), std)
        self.mean.copy_(mean)
        self.std.copy_(std)
