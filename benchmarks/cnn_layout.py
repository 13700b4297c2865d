"""Memory layout of the Nature CNN's DQN gradient step: NCHW (contiguous) against channels-last.

    python benchmarks/cnn_layout.py [--rounds R] [--steps N]

Times one DQN update on a batch of 32 stacked 84x84 frames (online forward with gradient,
target-network forward without, Huber TD loss, backward, fused Adam) in both layouts, with the
same weights, rounds interleaved so that machine load hits both alike; prints the median
milliseconds of each and, last, ``ratio_channels_last=X`` (contiguous time / channels-last time:
above 1 means channels-last is faster). It also checks that both layouts compute the same loss.
pnoise's ``NatureTorso`` runs channels-last because of this measurement.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pnoise_cli.agents.cnn import NATURE_CONVS, conv_output_size

BATCH, STACK, SCREEN, ACTIONS = 32, 4, 84, 4


def nature_q_network() -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = STACK
    for out_channels, kernel, stride in NATURE_CONVS:
        layers += [nn.Conv2d(channels, out_channels, kernel, stride), nn.ReLU()]
        channels = out_channels
    flat = channels * conv_output_size(SCREEN) ** 2
    layers += [nn.Flatten(), nn.Linear(flat, 512), nn.LayerNorm(512), nn.ReLU(), nn.Linear(512, ACTIONS)]
    return nn.Sequential(*layers)


class Update:
    """One layout's networks, optimizer and batch layout."""

    def __init__(self, net: nn.Sequential, layout: torch.memory_format) -> None:
        self.layout = layout
        self.net = copy.deepcopy(net).to(memory_format=layout)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=1e-4, fused=True)

    def step(self, obs: torch.Tensor, next_obs: torch.Tensor, actions: torch.Tensor) -> float:
        x = obs.to(torch.float32).div_(255.0).contiguous(memory_format=self.layout)
        x_next = next_obs.to(torch.float32).div_(255.0).contiguous(memory_format=self.layout)
        q = self.net(x).gather(1, actions[:, None]).squeeze(1)
        with torch.no_grad():
            target = 0.99 * self.target(x_next).max(dim=1).values
        loss = F.smooth_l1_loss(q, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach().item()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds; medians are compared")
    parser.add_argument("--steps", type=int, default=20, help="updates per timed round")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs = torch.randint(0, 256, (BATCH, STACK, SCREEN, SCREEN), dtype=torch.uint8)
    next_obs = torch.randint(0, 256, (BATCH, STACK, SCREEN, SCREEN), dtype=torch.uint8)
    actions = torch.randint(0, ACTIONS, (BATCH,))
    net = nature_q_network()
    updates = {
        "contiguous (NCHW)": Update(net, torch.contiguous_format),
        "channels-last": Update(net, torch.channels_last),
    }
    losses = [u.step(obs, next_obs, actions) for u in updates.values()]
    assert abs(losses[0] - losses[1]) <= 1e-5 * max(1.0, abs(losses[0])), losses  # the same maths
    times: dict[str, list[float]] = {name: [] for name in updates}
    for _ in range(args.rounds):
        for name, update in updates.items():
            start = time.perf_counter()
            for _ in range(args.steps):
                update.step(obs, next_obs, actions)
            times[name].append((time.perf_counter() - start) / args.steps * 1000)
    for name, ms in times.items():
        print(
            f"{name}: {statistics.median(ms):.1f} ms per update (median of {args.rounds}; "
            + ", ".join(f"{t:.1f}" for t in ms)
            + ")"
        )
    ratio = statistics.median(times["contiguous (NCHW)"]) / statistics.median(times["channels-last"])
    print(f"ratio_channels_last={ratio:.2f}")


if __name__ == "__main__":
    main()
