"""Networks: MLPs with layer normalization before each non-linearity (thesis eq. 4.5), and the
multi-head version Bootstrapped DQN uses.

Layer normalization is what lets one perturbation scale serve every layer (thesis 4.2), so every
hidden layer of a network that may be perturbed has it. Its gain and bias are never perturbed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple, cast

import torch
import torch.nn.functional as F
from torch import nn


def hidden_block(in_dim: int, out_dim: int, layer_norm: bool) -> list[nn.Module]:
    """Linear -> LayerNorm -> ReLU: eq. 4.5 with f = ReLU."""
    layers: list[nn.Module] = [nn.Linear(in_dim, out_dim)]
    if layer_norm:
        layers.append(nn.LayerNorm(out_dim))
    layers.append(nn.ReLU())
    return layers


class Dense(NamedTuple):
    """A hidden block Linear -> [LayerNorm] -> ReLU as its parameter tensors (the same objects the
    modules hold, so in-place updates stay visible); ``gain``/``shift`` are None without LayerNorm."""

    weight: torch.Tensor
    bias: torch.Tensor
    gain: torch.Tensor | None
    shift: torch.Tensor | None
    eps: float

    def map(self, f: Callable[[torch.Tensor], torch.Tensor]) -> Dense:
        """The block with ``f`` of each of its tensors (a missing gain and shift stay None)."""
        gain, shift = self.gain, self.shift
        return Dense(
            f(self.weight),
            f(self.bias),
            None if gain is None else f(gain),
            None if shift is None else f(shift),
            self.eps,
        )


def dense_blocks(
    blocks: nn.Sequential,
    linear: type[nn.Linear] | type[MultiHeadLinear] = nn.Linear,
    norm: type[nn.LayerNorm] | type[MultiHeadLayerNorm] = nn.LayerNorm,
) -> list[Dense]:
    """The hidden blocks of ``hidden_block`` layers, in order, as ``Dense`` tuples. With
    ``MultiHeadLinear`` and ``MultiHeadLayerNorm`` for ``linear`` and ``norm``, the per-head
    blocks of ``MultiHeadMLP``: (K, in, out) weights, (K, 1, out) biases, gains and shifts."""
    out: list[Dense] = []
    for m in blocks:
        if isinstance(m, linear):
            out.append(Dense(m.weight, m.bias, None, None, 0.0))
        elif isinstance(m, norm) and out and out[-1].gain is None:
            out[-1] = out[-1]._replace(gain=m.weight, shift=m.bias, eps=m.eps)
        elif not isinstance(m, nn.ReLU):
            raise TypeError(f"not a hidden block layer: {m}")
    return out


#: A gain of ones and a shift of zeros per (width, dtype, device), read only (``normalized``).
_UNIT_AFFINE: dict[tuple[int, torch.dtype, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}


def normalized(z: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Layer normalization of ``z`` over its last dimension without gain and shift (eq. 4.5's
    normalization alone): the normalized ``z``, its rows' means and 1/std.

    Through torch's kernel with a gain of ones and a shift of zeros: the same values, bit for bit
    (x 1 + 0; checked over widths 1-512, zero signs included, 2026-12-24), but torch's CPU kernel
    vectorizes only the path with both, and runs a scalar loop without them: 33 against 63 us on
    (8, 128, 64), 16 against 19 on (16, 32, 16), one thread, 2026-12-24."""
    width = z.shape[-1]
    key = (width, z.dtype, z.device)
    if key not in _UNIT_AFFINE:
        _UNIT_AFFINE[key] = (
            torch.ones(width, dtype=z.dtype, device=z.device),
            torch.zeros(width, dtype=z.dtype, device=z.device),
        )
    gain, shift = _UNIT_AFFINE[key]
    return torch.native_layer_norm(z, (width,), gain, shift, eps)


def run_blocks(x: torch.Tensor, blocks: list[Dense]) -> torch.Tensor:
    """The forward pass of ``blocks`` as straight functional calls (no nn.Module.__call__)."""
    for w, b, gain, shift, eps in blocks:
        x = F.linear(x, w, b)
        if gain is not None:
            x = F.layer_norm(x, (w.shape[0],), gain, shift, eps)
        x = torch.relu(x)
    return x


class MLP(nn.Module):
    """Fully connected network: hidden blocks of eq. 4.5, then a linear output layer.

    ``fast_forward`` is ``forward`` as functional calls on the same tensors: the same result without
    the per-layer module overhead, for the small per-step passes (acting, distances).
    """

    def __init__(
        self, in_dim: int, hidden_sizes: Sequence[int], out_dim: int, layer_norm: bool = True
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for size in hidden_sizes:
            layers += hidden_block(width, size, layer_norm)
            width = size
        output = nn.Linear(width, out_dim)
        layers.append(output)
        self.layers = nn.Sequential(*layers)
        # Plain attributes holding the parameters themselves: deepcopy maps them to the copy's.
        # Cast: torch types Sequential[slice] as a Module, but a slice of a Sequential is one.
        self.hidden_tensors = dense_blocks(cast(nn.Sequential, self.layers[:-1]))
        self.output_tensors: tuple[torch.Tensor, torch.Tensor] = (output.weight, output.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)

    def fast_forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(run_blocks(x, self.hidden_tensors), *self.output_tensors)


class MultiHeadLinear(nn.Module):
    """K independent linear layers evaluated as one batched matmul: (K, B, in) -> (K, B, out).

    Each head is initialized like ``nn.Linear`` (uniform in +-1/sqrt(in)).
    """

    perturbable = True  # weights and biases, like nn.Linear

    def __init__(self, heads: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / in_dim**0.5
        self.weight = nn.Parameter(torch.empty(heads, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(heads, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class MultiHeadLayerNorm(nn.Module):
    """Layer normalization over the last dimension with a separate gain and bias per head."""

    eps = 1e-5  # F.layer_norm's default

    def __init__(self, heads: int, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(heads, 1, dim))
        self.bias = nn.Parameter(torch.zeros(heads, 1, dim))
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, (self.dim,), eps=self.eps) * self.weight + self.bias


def run_head_blocks(x: torch.Tensor, blocks: list[Dense]) -> torch.Tensor:
    """The forward pass of per-head ``blocks`` on (K, B, in) as straight functional calls: the
    ops of the modules' forwards, so the same result."""
    for w, b, gain, shift, eps in blocks:
        x = torch.baddbmm(b, x, w)
        if gain is not None and shift is not None:
            x = normalized(x, eps)[0] * gain + shift
        x = torch.relu(x)
    return x


class MultiHeadMLP(nn.Module):
    """Bootstrapped DQN's network: a shared torso of ``shared_layers`` hidden blocks, then K heads
    with the remaining hidden blocks and their own output layer (thesis 2.3.2, footnote 4).

    forward(x: (B, in)) -> (K, B, out). During training the torso's gradient is divided by K, as
    in Osband et al. (2016), so the shared layers learn at the rate of a single head.
    """

    def __init__(
        self,
        in_dim: int,
        hidden_sizes: Sequence[int],
        out_dim: int,
        heads: int,
        shared_layers: int,
        layer_norm: bool = True,
    ) -> None:
        super().__init__()
        if not 0 <= shared_layers <= len(hidden_sizes):
            raise ValueError(f"shared_layers must be in 0..{len(hidden_sizes)}, got {shared_layers}")
        self.heads = heads
        torso: list[nn.Module] = []
        width = in_dim
        for size in hidden_sizes[:shared_layers]:
            torso += hidden_block(width, size, layer_norm)
            width = size
        self.torso = nn.Sequential(*torso)
        head_layers: list[nn.Module] = []
        for size in hidden_sizes[shared_layers:]:
            head_layers.append(MultiHeadLinear(heads, width, size))
            if layer_norm:
                head_layers.append(MultiHeadLayerNorm(heads, size))
            head_layers.append(nn.ReLU())
            width = size
        output = MultiHeadLinear(heads, width, out_dim)
        head_layers.append(output)
        self.head_layers = nn.Sequential(*head_layers)
        # The parameters themselves, as MLP keeps them: for the functional pass and the update's
        # hand-written backward (pnoise_cli/agents/flat.py).
        self.torso_tensors = dense_blocks(self.torso)
        self.head_tensors = dense_blocks(
            cast(nn.Sequential, self.head_layers[:-1]), MultiHeadLinear, MultiHeadLayerNorm
        )
        self.output_tensors: tuple[torch.Tensor, torch.Tensor] = (output.weight, output.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = self.torso(x)
        if features.requires_grad and len(self.torso) > 0:
            features.register_hook(lambda grad: grad / self.heads)
        return self.head_layers(features.unsqueeze(0).expand(self.heads, -1, -1))

    def fast_forward(self, x: torch.Tensor) -> torch.Tensor:
        """``forward`` as functional calls on the same tensors (no gradient hook: for passes
        without autograd)."""
        features = run_blocks(x, self.torso_tensors).unsqueeze(0).expand(self.heads, -1, -1)
        w_out, b_out = self.output_tensors
        return torch.baddbmm(b_out, run_head_blocks(features, self.head_tensors), w_out)
