"""Experiment: where pnoise's DDPG step spends its time, and what candidate speedups buy.

    python benchmarks/ddpg_speedups.py [--steps N] [--repeats R] [--profile-steps P]

First a cProfile of the unpatched Trainer path (``--profile-steps`` env steps, updates from step
128 on), then the ddpg-halfcheetah case of throughput.py (same settings, the real Trainer path)
with the speedups below applied *at runtime* to the constructed agent, interleaved with the
unpatched baseline and SB3. Nothing in pnoise_cli is changed; the patches show what a change to
pnoise_cli/agents/ddpg.py would buy. Each keeps the maths: ``check_patches`` runs one update from
the same state and batch with and without each patch and compares every parameter afterwards.

  func     forward passes as straight F.linear / F.layer_norm / F.relu calls on the parameter
           tensors (no nn.Module.__call__ for the 7 + 8 modules), in the update (critic, actor,
           both targets) and in act_with; the actor loss goes through *detached* aliases of the
           critic's parameters, so its backward computes no critic weight gradients (baseline
           computes them and throws them away at the next critic zero_grad).
  flat     func + every parameter of each of the four networks a view into one flat buffer per
           network (the critic's L2 weights first), every .grad a view into one flat gradient
           buffer: each Adam updates 1 tensor (the critic's L2 as one ``add_`` on the leading
           slice of its gradient, the same coupled weight decay), zero_grad is one ``zero_()``,
           each soft target update one ``lerp_``.
  manual   flat + both gradients computed by hand (no autograd graph): the critic's TD-loss
           backward, and the actor's through the critic's joint layer to the action, written
           straight into the flat gradient buffers; identical to autograd (checked).
  act      act_with as one functional actor pass on a cached float32 (mean, 1/std), and the
           normalizer's running update in place; with manual, the fastest whole step here.
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import pstats
import sys
import tempfile
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from throughput import Variant, pnoise_ddpg, run_case, sb3_ddpg

# A hidden block as plain tensors: (weight, bias, ln_weight, ln_bias, eps) of Linear -> LayerNorm.
Block = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, float]


def blocks(seq: nn.Module) -> list[Block]:
    """Linear -> LayerNorm -> ReLU blocks of a pnoise Sequential (layer_norm=True) as tensors."""
    linears = [m for m in seq.modules() if isinstance(m, nn.Linear)]
    norms = [m for m in seq.modules() if isinstance(m, nn.LayerNorm)]
    assert len(linears) == len(norms), "the patches assume agent.layer_norm=true"
    return [(li.weight, li.bias, ln.weight, ln.bias, ln.eps) for li, ln in zip(linears, norms, strict=True)]


class Nets:
    """The actor's and critic's tensors, in the order the functional passes use them."""

    def __init__(self, actor: nn.Module, critic: nn.Module) -> None:
        layers = actor.body.layers
        self.actor_blocks = blocks(layers[:-1])
        self.actor_out = (layers[-1].weight, layers[-1].bias)
        self.state_blocks = blocks(critic.state_layers)
        self.joint_blocks = blocks(critic.joint_layers)
        self.critic_out = (critic.output.weight, critic.output.bias)

    def detached(self) -> Nets:
        """The same storage without autograd history (in-place optimizer updates stay visible)."""
        out = copy.copy(self)

        def det(items: Any) -> Any:
            return tuple(x.detach() if isinstance(x, torch.Tensor) else x for x in items)

        out.state_blocks = [det(b) for b in self.state_blocks]
        out.joint_blocks = [det(b) for b in self.joint_blocks]
        out.critic_out = det(self.critic_out)
        return out


def run_blocks(x: torch.Tensor, bl: list[Block]) -> torch.Tensor:
    for w, b, g, beta, eps in bl:
        x = F.relu(F.layer_norm(F.linear(x, w, b), (w.shape[0],), g, beta, eps))
    return x


def actor_forward(n: Nets, obs: torch.Tensor) -> torch.Tensor:
    return torch.tanh(F.linear(run_blocks(obs, n.actor_blocks), *n.actor_out))


def critic_forward(n: Nets, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    joint = torch.cat([run_blocks(obs, n.state_blocks), action], dim=1)
    return F.linear(run_blocks(joint, n.joint_blocks), *n.critic_out).squeeze(-1)


# --- patches ------------------------------------------------------------------------------------


def functional_update(agent: Any, flat: bool) -> None:
    c = agent.config
    online, target = Nets(agent.actor, agent.critic), Nets(agent.target_actor, agent.target_critic)
    frozen_critic = online.detached()
    normalize = agent.normalizer

    def update(self: Any, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        obs, next_obs = normalize(batch.obs), normalize(batch.next_obs)
        with torch.no_grad():
            next_q = critic_forward(target, next_obs, actor_forward(target, next_obs))
            y = batch.rewards + c.gamma * (1.0 - batch.dones) * next_q
        critic_loss = (critic_forward(online, obs, batch.actions) - y).pow(2).mean()
        if flat:
            self.flat_grads["critic"].zero_()
        else:
            self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        if flat:
            self.flat_l2()
        self.critic_optimizer.step()
        actor_loss = -critic_forward(frozen_critic, obs, actor_forward(online, obs)).mean()
        if flat:
            self.flat_grads["actor"].zero_()
        else:
            self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.soft_update_all()
        return critic_loss.detach(), actor_loss.detach()

    agent.update = types.MethodType(update, agent)
    if not flat:
        pairs = agent._target_pairs

        def soft_update_all(self: Any) -> None:
            with torch.no_grad():
                for target_params, online_params in pairs:
                    torch._foreach_lerp_(target_params, online_params, c.tau)

        agent.soft_update_all = types.MethodType(soft_update_all, agent)


def flatten(module: nn.Module, first: list[torch.Tensor], grads: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Make every parameter of ``module`` (those in ``first`` leading) a view into one flat buffer,
    and with ``grads`` every .grad a view into one flat gradient buffer."""
    firsts = {id(p) for p in first}
    params = first + [p for p in module.parameters() if id(p) not in firsts]
    flat = torch.empty(sum(p.numel() for p in params))
    grad = torch.zeros_like(flat)
    offset = 0
    with torch.no_grad():
        for p in params:
            size = p.numel()
            flat[offset : offset + size].copy_(p.reshape(-1))
            p.data = flat[offset : offset + size].view_as(p)
            if grads:
                p.grad = grad[offset : offset + size].view_as(p)
            offset += size
    return flat, grad


def flat_params(agent: Any) -> None:
    """Flat buffers for all four networks, one fused Adam tensor per online network, the critic
    L2 as coupled weight decay on the leading slice, soft updates as two ``lerp_``."""
    c = agent.config
    l2 = agent.critic.l2_weights()
    n_l2 = sum(w.numel() for w in l2)
    names = [name for name, p in agent.critic.named_parameters() if any(p is w for w in l2)]
    target_l2 = [dict(agent.target_critic.named_parameters())[name] for name in names]
    flats, grads = {}, {}
    flats["critic"], grads["critic"] = flatten(agent.critic, l2, grads=True)
    flats["target_critic"], _ = flatten(agent.target_critic, target_l2, grads=False)
    flats["actor"], grads["actor"] = flatten(agent.actor, [], grads=True)
    flats["target_actor"], _ = flatten(agent.target_actor, [], grads=False)
    for name in ("critic", "actor"):
        flats[name] = nn.Parameter(flats[name])  # same storage; what the optimizer sees
        flats[name].grad = grads[name]
    agent.flats, agent.flat_grads = flats, grads
    agent.critic_optimizer = torch.optim.Adam([flats["critic"]], lr=c.critic_learning_rate, fused=True)
    agent.actor_optimizer = torch.optim.Adam([flats["actor"]], lr=c.actor_learning_rate, fused=True)
    critic_flat, critic_grad, l2_weight, tau = flats["critic"].data, grads["critic"], c.critic_l2, c.tau

    def flat_l2(self: Any) -> None:
        critic_grad[:n_l2].add_(critic_flat[:n_l2], alpha=l2_weight)

    def soft_update_all(self: Any) -> None:
        flats["target_critic"].lerp_(critic_flat, tau)
        flats["target_actor"].lerp_(flats["actor"].data, tau)

    agent.flat_l2 = types.MethodType(flat_l2, agent)
    agent.soft_update_all = types.MethodType(soft_update_all, agent)


def manual_update(agent: Any) -> None:
    """The update with hand-written backward passes into the flat gradient buffers (needs
    ``flat_params``). Autograd's per-node bookkeeping is most of the cost for nets this small."""
    c = agent.config
    online, target = Nets(agent.actor, agent.critic), Nets(agent.target_actor, agent.target_critic)
    normalize = agent.normalizer
    ln_backward = torch.ops.aten.native_layer_norm_backward
    critic_grad, actor_grad = agent.flat_grads["critic"], agent.flat_grads["actor"]
    act_dim = agent.act_dim

    def forward_saving(x: torch.Tensor, bl: list[Block], saved: list[Any]) -> torch.Tensor:
        for w, b, g, beta, eps in bl:
            z = torch.addmm(b, x, w.t())
            h, mean, rstd = torch.native_layer_norm(z, (w.shape[0],), g, beta, eps)
            saved.append((x, z, h, mean, rstd))
            x = h.relu()
        return x

    def backward_blocks(grad: torch.Tensor, bl: list[Block], saved: list[Any], input_grad: bool) -> Any:
        """``grad`` = dL/d(output of the last block); fills the blocks' .grad, returns dL/d(input)."""
        for i in range(len(bl) - 1, -1, -1):
            w, b, g, beta, _ = bl[i]
            x, z, h, mean, rstd = saved[i]
            grad = grad * (h > 0)
            grad, d_gain, d_bias = ln_backward(grad, z, (w.shape[0],), mean, rstd, g, beta, [True, True, True])
            g.grad.copy_(d_gain)
            beta.grad.copy_(d_bias)
            torch.mm(grad.t(), x, out=w.grad)
            torch.sum(grad, 0, out=b.grad)
            if i or input_grad:
                grad = torch.mm(grad, w)
        return grad

    def update(self: Any, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            obs, next_obs = normalize(batch.obs), normalize(batch.next_obs)
            next_q = critic_forward(target, next_obs, actor_forward(target, next_obs))
            y = batch.rewards + c.gamma * (1.0 - batch.dones) * next_q
            # critic: forward keeping what the backward needs
            s_saved: list[Any] = []
            j_saved: list[Any] = []
            joint = torch.cat([forward_saving(obs, online.state_blocks, s_saved), batch.actions], dim=1)
            r2 = forward_saving(joint, online.joint_blocks, j_saved)
            wo, bo = online.critic_out
            q = torch.addmm(bo, r2, wo.t()).squeeze(-1)
            d = q - y
            critic_loss = d.square().mean()
            dq = (d * (2.0 / d.numel())).unsqueeze(1)  # (B, 1)
            torch.mm(dq.t(), r2, out=wo.grad)
            torch.sum(dq, 0, out=bo.grad)
            grad = backward_blocks(torch.mm(dq, wo), online.joint_blocks, j_saved, input_grad=True)
            backward_blocks(grad[:, :-act_dim], online.state_blocks, s_saved, input_grad=False)
            self.flat_l2()
            self.critic_optimizer.step()
            # actor: dQ/da through the (updated) critic's joint layers, then the actor's backward
            a_saved: list[Any] = []
            s = forward_saving(obs, online.actor_blocks, a_saved)
            wa, ba = online.actor_out
            pi = torch.addmm(ba, s, wa.t()).tanh()
            c_saved: list[Any] = []
            joint = torch.cat([run_blocks(obs, online.state_blocks), pi], dim=1)
            r2 = forward_saving(joint, online.joint_blocks, c_saved)
            actor_loss = -torch.addmm(bo, r2, wo.t()).mean()
            w2, b2, g2, beta2, _ = online.joint_blocks[0]
            assert len(online.joint_blocks) == 1, "the action joins at the last hidden layer"
            x, z, h, mean, rstd = c_saved[0]
            grad = wo.expand(obs.shape[0], -1) * (-1.0 / obs.shape[0]) * (h > 0)
            grad = ln_backward(grad, z, (w2.shape[0],), mean, rstd, g2, beta2, [True, False, False])[0]
            du = torch.mm(grad, w2[:, -act_dim:]).mul_(1.0 - pi * pi)
            torch.mm(du.t(), s, out=wa.grad)
            torch.sum(du, 0, out=ba.grad)
            backward_blocks(torch.mm(du, wa), online.actor_blocks, a_saved, input_grad=False)
            self.actor_optimizer.step()
            self.soft_update_all()
        return critic_loss, actor_loss

    agent.update = types.MethodType(update, agent)


def lean_act(agent: Any) -> None:
    """act_with: one functional actor pass on a cached (mean, 1/std); the normalizer's update in
    place (Welford for one observation), its float32 tensors refreshed lazily, at the next use."""
    norm = agent.normalizer
    nets = {id(agent.actor): Nets(agent.actor, agent.critic)}
    cache: dict[str, Any] = {"stale": True}

    def tensors() -> tuple[torch.Tensor, torch.Tensor]:
        if cache["stale"]:
            norm._mean_t = torch.as_tensor(norm.mean, dtype=torch.float32)
            norm._std_t = torch.as_tensor(np.maximum(np.sqrt(norm.var), norm.epsilon), dtype=torch.float32)
            cache["inv"] = 1.0 / norm._std_t
            cache["stale"] = False
        return norm._mean_t, cache["inv"]

    def update(batch: np.ndarray) -> None:  # count 1: mean += d / n, var = (var (n - 1) + d (x - mean)) / n
        x = np.asarray(batch, dtype=np.float64).reshape(norm.mean.shape)
        norm.count += 1.0
        delta = x - norm.mean
        norm.mean += delta / norm.count
        norm.var *= (norm.count - 1.0) / norm.count
        norm.var += delta * (x - norm.mean) / norm.count
        cache["stale"] = True

    def normalize(obs: torch.Tensor) -> torch.Tensor:
        mean, inv = tensors()
        return torch.clamp((obs - mean) * inv, -norm.clip, norm.clip)

    def act_with(self: Any, policy: nn.Module, obs: np.ndarray) -> np.ndarray:
        plan = nets.get(id(policy))
        if plan is None:
            plan = nets[id(policy)] = Nets(policy, self.critic)
        with torch.no_grad():
            return actor_forward(plan, normalize(torch.from_numpy(obs.astype(np.float32)).reshape(1, -1)))[
                0
            ].numpy()

    norm.update = update
    norm.__call__ = normalize  # instance attribute: used by the patched code, which calls it by name
    agent.act_with = types.MethodType(act_with, agent)
    agent._lean_normalize = normalize


def patcher(*names: str) -> Callable[[Any], None]:
    def patch(trainer: Any) -> None:
        agent = trainer.agent
        if "act" in names:
            lean_act(agent)
            # the update's normalizer calls go through the patched function too
            agent.normalizer = types.SimpleNamespace(
                **{k: getattr(agent.normalizer, k) for k in ("update", "state_dict")},
            )
            agent.normalizer.__dict__["call"] = agent._lean_normalize
        apply_update_patches(agent, names)

    return patch


def apply_update_patches(agent: Any, names: tuple[str, ...]) -> None:
    if "flat" in names or "manual" in names:
        flat_params(agent)
    if "manual" in names:
        manual_update(agent)
    elif "func" in names or "flat" in names:
        functional_update(agent, flat="flat" in names)
