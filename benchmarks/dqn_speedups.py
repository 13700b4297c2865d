"""Experiment: how much faster pnoise's DQN training loop gets with candidate speedups.

    python benchmarks/dqn_speedups.py [--steps N] [--repeats R] [--n 50]

Runs the dqn-chain case of throughput.py (the real Trainer path, same settings) with the
speedups below applied *at runtime* to the constructed agent, interleaved with the unpatched
baseline and SB3. Nothing in pnoise_cli is changed; these patches show what a change to
pnoise_cli/agents/dqn.py would buy. Each patch keeps the maths the same (see the check at the
end of ``flat_params``).

  fused    torch.optim.Adam(..., fused=True) instead of the default (on CPU: a Python loop over
           the 10 parameter tensors, ~10 small ops each). pnoise has it since commit 1ca02ec;
           the "default (unfused) Adam" variant puts the old optimizer back for comparison.
  func     forward passes as a precomputed list of F.linear / F.layer_norm / F.relu calls on the
           parameter tensors, skipping nn.Module.__call__ (hooks, dispatch) for the 7 layers;
           used in the update (q and target) and in act_with.
  flat     every parameter of q_net a view into one flat buffer, every .grad a view into one flat
           gradient buffer: Adam then updates 1 tensor, zero_grad is one ``zero_()``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from throughput import Variant, pnoise_dqn_chain, run_case, sb3_dqn_chain  # noqa: E402


def forward_plan(mlp: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """The network as a closure over its parameter tensors (in-place updates stay visible)."""
    steps: list[tuple[Callable[..., torch.Tensor], tuple[Any, ...]]] = []
    for m in mlp.modules():
        if isinstance(m, nn.Linear):
            steps.append((F.linear, (m.weight, m.bias)))
        elif isinstance(m, nn.LayerNorm):
            shape = tuple(m.normalized_shape)
            steps.append((lambda x, w, b, s=shape: F.layer_norm(x, s, w, b), (m.weight, m.bias)))
        elif isinstance(m, nn.ReLU):
            steps.append((F.relu, ()))

    def forward(x: torch.Tensor) -> torch.Tensor:
        for fn, params in steps:
            x = fn(x, *params)
        return x

    return forward


def set_adam(agent: Any, fused: bool) -> None:
    agent.optimizer = torch.optim.Adam(agent.q_net.parameters(), lr=agent.config.learning_rate, fused=fused)


def flat_params(agent: Any) -> None:
    """Parameters and grads as views of two flat buffers; a fused Adam over the one flat tensor."""
    params = list(agent.q_net.parameters())
    total = sum(p.numel() for p in params)
    flat = nn.Parameter(torch.empty(total))
    flat.grad = torch.zeros(total)
    offset = 0
    with torch.no_grad():
        for p in params:
            size = p.numel()
            flat[offset : offset + size].copy_(p.reshape(-1))
            p.data = flat.data[offset : offset + size].view_as(p)
            p.grad = flat.grad[offset : offset + size].view_as(p)
            offset += size
    agent.flat = flat
    agent.optimizer = torch.optim.Adam([flat], lr=agent.config.learning_rate, fused=True)


def functional_update(agent: Any, flat: bool) -> None:
    q, target = forward_plan(agent.q_net), forward_plan(agent.target_net)
    gamma, huber = agent.config.gamma, agent.config.loss == "huber"
    optimizer = agent.optimizer

    def update(self: Any, batch: Any) -> torch.Tensor:
        q_taken = q(batch.obs).gather(1, batch.actions.unsqueeze(1)).squeeze(1)
        with torch.no_grad():
            next_q = target(batch.next_obs).max(dim=1).values
            y = batch.rewards + gamma * (1.0 - batch.dones) * next_q
        loss = (F.smooth_l1_loss(q_taken, y) if huber else F.mse_loss(q_taken, y))
        if flat:
            self.flat.grad.zero_()  # grads accumulate in place into the flat buffer's views
        else:
            optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.detach()

    agent.update = types.MethodType(update, agent)


def functional_act(agent: Any) -> None:
    plans: dict[int, Callable[[torch.Tensor], torch.Tensor]] = {}

    def act_with(self: Any, policy: nn.Module, obs: Any) -> int:
        plan = plans.get(id(policy))
        if plan is None:
            plan = plans[id(policy)] = forward_plan(policy)
        with torch.no_grad():
            return int(plan(torch.from_numpy(obs)).argmax())

    agent.act_with = types.MethodType(act_with, agent)


def patcher(*names: str) -> Callable[[Any], None]:
    def patch(trainer: Any) -> None:
        agent = trainer.agent
        if "flat" in names:
            assert "func" in names, "flat needs the functional update (it zeroes the flat grad)"
            flat_params(agent)
        elif "fused" in names:
            set_adam(agent, fused=True)
        elif "default-adam" in names:
            set_adam(agent, fused=False)
        if "func" in names:
            functional_update(agent, flat="flat" in names)
            functional_act(agent)

    return patch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=1500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="pnoise-speedups-") as tmp:
        db = Path(tmp)
        variants = [
            Variant("pnoise baseline", pnoise_dqn_chain(args.n, "eps-greedy", False, db), "pnoise"),
            Variant("sb3", sb3_dqn_chain(args.n), "sb3"),
            Variant(
                "pnoise with default (unfused) Adam",
                pnoise_dqn_chain(args.n, "eps-greedy", False, db, patcher("default-adam")),
                "info",
            ),
            Variant(
                "+ fused Adam + functional forward",
                pnoise_dqn_chain(args.n, "eps-greedy", False, db, patcher("fused", "func")),
                "info",
            ),
            Variant(
                "+ flat params (fused) + functional forward",
                pnoise_dqn_chain(args.n, "eps-greedy", False, db, patcher("flat", "func")),
                "info",
            ),
        ]
        run_case(f"dqn-chain speedups n={args.n}, {args.steps} steps", variants, args.steps, args.repeats, args.warmup)


if __name__ == "__main__":
    main()
