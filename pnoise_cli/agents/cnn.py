"""The Nature CNN of Mnih et al. (2015) as thesis 5.2.2 uses it: 3 convolutional layers (32 filters
8x8 stride 4, 64 filters 4x4 stride 2, 64 filters 3x3 stride 1), ReLU after each, then a fully
connected part with layer normalization (512 units, Linear -> LayerNorm -> ReLU, then a linear
output layer).

Parameter noise perturbs only the fully connected part: ``nn.Conv2d`` is not perturbable
(``explorers.param_noise.is_perturbable``), so the convs of a perturbed copy are plain copies
("the convolutional part of the network is concerned with extracting features", thesis 5.2.2).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pnoise_cli.agents.networks import MLP

#: (out_channels, kernel, stride) of the Nature CNN's convolutions.
NATURE_CONVS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))


def conv_output_size(size: int) -> int:
    """Side of the feature map the Nature convs leave of a ``size`` x ``size`` input (84 -> 7)."""
    for _, kernel, stride in NATURE_CONVS:
        size = (size - kernel) // stride + 1
    return size


class NatureTorso(nn.Module):
    """uint8 frames (B, C, H, W) -> features (B, 64 * 7 * 7). Pixels are scaled to [0, 1] here
    (thesis 5.2.1), so observations and the replay memory stay uint8.

    The convolutions run in channels-last memory layout (weights and activations): the same
    maths, but oneDNN's (and cuDNN's) NHWC kernels are faster; a DQN gradient step on a batch of
    32 took ~20% less time on the CPU (benchmarks/README.md). Inputs may come in either layout.
    """

    def __init__(self, in_channels: int = 4, screen_size: int = 84) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = in_channels
        for out_channels, kernel, stride in NATURE_CONVS:
            layers += [nn.Conv2d(channels, out_channels, kernel, stride), nn.ReLU()]
            channels = out_channels
        layers.append(nn.Flatten())
        # Module.to takes memory_format (documented, and at runtime); torch's overloads of it omit it.
        self.layers = nn.Sequential(*layers).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.out_dim = channels * conv_output_size(screen_size) ** 2

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        # Re-lay the uint8 frames, not the 4x larger float copy (3 ms less per batch of 32 here).
        pixels = frames.contiguous(memory_format=torch.channels_last).to(torch.float32).div_(255.0)
        return self.layers(pixels)


def fc_head(in_dim: int, hidden_sizes: Sequence[int], out_dim: int, layer_norm: bool = True) -> MLP:
    """The fully connected part: Linear -> LayerNorm -> ReLU per hidden layer, linear output."""
    return MLP(in_dim, hidden_sizes, out_dim, layer_norm)


class CNNQNetwork(nn.Module):
    """Q(s, .) = head(torso(s)): the Nature CNN with LayerNorm in its FC part."""

    def __init__(
        self,
        in_channels: int,
        screen_size: int,
        hidden_sizes: Sequence[int],
        n_actions: int,
        layer_norm: bool = True,
    ) -> None:
        super().__init__()
        self.torso = NatureTorso(in_channels, screen_size)
        self.head = fc_head(self.torso.out_dim, hidden_sizes, n_actions, layer_norm)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.torso(frames))
