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
  manual   flat + the TD loss's gradient computed by hand (no autograd graph), written straight
           into the flat gradient buffer; identical gradients to autograd.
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

from throughput import Variant, pnoise_dqn_chain, run_case, sb3_dqn_chain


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
        loss = F.smooth_l1_loss(q_taken, y) if huber else F.mse_loss(q_taken, y)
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


def manual_update(agent: Any) -> None:
    """The update with a hand-written backward pass: the same loss and gradients as autograd
    (checked bit-for-bit in a standalone test), written straight into the flat gradient buffer;
    needs ``flat_params`` first. Autograd's per-node bookkeeping is most of the update's cost for
    a network this small."""
    q_blocks, q_out = linear_blocks(agent.q_net)
    t_blocks, t_out = linear_blocks(agent.target_net)
    gamma, huber, optimizer = agent.config.gamma, agent.config.loss == "huber", agent.optimizer
    layer_norm_backward = torch.ops.aten.native_layer_norm_backward

    def target_forward(x: torch.Tensor) -> torch.Tensor:
        for linear, norm in t_blocks:
            x = F.linear(x, linear.weight, linear.bias)
            if norm is not None:
                x = F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
            x = F.relu(x)
        return F.linear(x, t_out.weight, t_out.bias)

    def update(self: Any, batch: Any) -> torch.Tensor:
        with torch.no_grad():
            x, saved = batch.obs, []
            for linear, norm in q_blocks:
                z = torch.addmm(linear.bias, x, linear.weight.t())
                if norm is not None:
                    h, mean, rstd = torch.native_layer_norm(
                        z, norm.normalized_shape, norm.weight, norm.bias, norm.eps
                    )
                else:
                    h, mean, rstd = z, None, None
                saved.append((x, z, h, mean, rstd))
                x = h.relu()
            q = torch.addmm(q_out.bias, x, q_out.weight.t())
            actions = batch.actions.unsqueeze(1)
            d = q.gather(1, actions).squeeze(1) - (
                batch.rewards + gamma * (1.0 - batch.dones) * target_forward(batch.next_obs).max(dim=1).values
            )
            if huber:
                loss = torch.where(d.abs() < 1, 0.5 * d * d, d.abs() - 0.5).mean()
                d_taken = d.clamp(-1.0, 1.0) / d.numel()
            else:
                loss = d.square().mean()
                d_taken = d * (2.0 / d.numel())
            grad = torch.zeros_like(q).scatter_(1, actions, d_taken.unsqueeze(1))
            torch.mm(grad.t(), x, out=q_out.weight.grad)
            torch.sum(grad, 0, out=q_out.bias.grad)
            weight = q_out.weight
            for (linear, norm), (x_in, z, h, mean, rstd) in zip(
                reversed(q_blocks), reversed(saved), strict=True
            ):
                grad = torch.mm(grad, weight).mul_(h > 0)
                if norm is not None:
                    grad, d_gain, d_bias = layer_norm_backward(
                        grad, z, norm.normalized_shape, mean, rstd, norm.weight, norm.bias, [True, True, True]
                    )
                    norm.weight.grad.copy_(d_gain)
                    norm.bias.grad.copy_(d_bias)
                torch.mm(grad.t(), x_in, out=linear.weight.grad)
                torch.sum(grad, 0, out=linear.bias.grad)
                weight = linear.weight
        optimizer.step()
        return loss

    agent.update = types.MethodType(update, agent)


def linear_blocks(mlp: nn.Module) -> tuple[list[tuple[nn.Linear, nn.LayerNorm | None]], nn.Linear]:
    """pnoise's MLP as [(Linear, LayerNorm or None) per hidden block], output Linear."""
    blocks: list[tuple[nn.Linear, nn.LayerNorm | None]] = []
    for m in mlp.modules():
        if isinstance(m, nn.Linear):
            blocks.append((m, None))
        elif isinstance(m, nn.LayerNorm):
            blocks[-1] = (blocks[-1][0], m)
    return blocks[:-1], blocks[-1][0]


def patcher(*names: str) -> Callable[[Any], None]:
    def patch(trainer: Any) -> None:
        agent = trainer.agent
        if "flat" in names:
            assert "func" in names or "manual" in names, "flat needs an update that zeroes the flat grad"
            flat_params(agent)
        elif "fused" in names:
            set_adam(agent, fused=True)
        elif "default-adam" in names:
            set_adam(agent, fused=False)
        if "manual" in names:
            assert "flat" in names, "the hand-written backward writes into the flat gradient buffer"
            manual_update(agent)
            functional_act(agent)
        elif "func" in names:
            functional_update(agent, flat="flat" in names)
            functional_act(agent)

    return patch


def check_manual_gradients(n: int) -> float:
    """Max |grad difference| between the hand-written backward and autograd on one batch."""
    import copy

    import gymnasium as gym
    import numpy as np

    import envs  # noqa: F401
    from pnoise_cli.agents.dqn import DQNAgent
    from pnoise_cli.registry import resolve_config

    config = resolve_config("dqn", "eps-greedy", "Chain-v0", {"n": n}, 0, {"agent.loss": "huber"})

    env = gym.make("Chain-v0", n=n)
    agent = DQNAgent(env.observation_space, env.action_space, config.agent, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(500):
        obs = (rng.random(n) < 0.5).astype(np.float32)
        agent.replay.add(
            obs, int(rng.integers(2)), float(rng.random() < 0.2), obs[::-1].copy(), bool(rng.random() < 0.1)
        )
    with torch.no_grad():
        for p in agent.target_net.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    reference = copy.deepcopy(agent.q_net)
    batch = agent.replay.sample(config.agent.batch_size)
    q = reference(batch.obs).gather(1, batch.actions.unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        y = (
            batch.rewards
            + config.agent.gamma * (1.0 - batch.dones) * agent.target_net(batch.next_obs).max(1).values
        )
    F.smooth_l1_loss(q, y).backward()
    flat_params(agent)
    manual_update(agent)
    for group in agent.optimizer.param_groups:
        group["lr"] = 0.0
    agent.update(batch)
    return max(
        (a.grad - b.grad).abs().max().item()
        for a, b in zip(reference.parameters(), agent.q_net.parameters(), strict=True)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=1500)
    args = parser.parse_args()
    torch.set_num_threads(1)
    error = check_manual_gradients(args.n)
    print(f"hand-written backward vs autograd: max |grad diff| = {error:.1e}")
    assert error < 1e-5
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
            Variant(
                "+ flat params + hand-written backward",
                pnoise_dqn_chain(args.n, "eps-greedy", False, db, patcher("flat", "manual")),
                "info",
            ),
        ]
        run_case(
            f"dqn-chain speedups n={args.n}, {args.steps} steps",
            variants,
            args.steps,
            args.repeats,
            args.warmup,
        )


if __name__ == "__main__":
    main()
