"""Experiment: where pnoise's DDPG step spends its time, and what candidate speedups buy.

    python benchmarks/ddpg_speedups.py [--steps N] [--repeats R] [--profile-steps P]

1. ``check_patches``: one update from the same agent state and batch with and without each patch
   (learning rates 0, so gradients stay comparable); the losses, Adam's first moments (the
   gradient including the critic's L2 term) and the soft-updated targets must agree to 1e-6.
2. A cProfile of the unpatched Trainer path (``--profile-steps`` env steps, updates from step
   128 on), summarized per part of the step, then the top functions by own time.
3. The update alone, per patch set, interleaved (microseconds per ``agent.update``, and per
   ``act_with`` + normalizer update).
4. The ddpg-halfcheetah case of throughput.py (same settings, the real Trainer path) with the
   patches applied *at runtime* to the constructed agent, interleaved with the unpatched
   baseline and SB3.

Nothing in pnoise_cli is changed; the patches show what a change to pnoise_cli/agents/ddpg.py
(and agents/normalizer.py) would buy. Patch sets are cumulative:

  func     the update's forward passes as straight F.linear / F.layer_norm / F.relu calls on the
           parameter tensors (no nn.Module.__call__ for the 7 + 8 modules of actor and critic,
           online and target); the actor loss goes through *detached* aliases of the critic's
           parameters, so its backward computes no critic weight gradients (the baseline computes
           them and throws them away at the next critic zero_grad).
  flat     func + every parameter of each of the four networks a view into one flat buffer per
           network (the critic's L2 weights first), every .grad a view into one flat gradient
           buffer: each Adam updates 1 tensor (the critic's L2 as one ``add_`` on the leading
           slice of its gradient: the same coupled weight decay), zero_grad is one ``zero_()``,
           each soft target update one ``lerp_``.
  adam     flat + ``FlatAdam``: the two calls torch.optim.Adam(fused=True) ends in
           (``_foreach_add_`` on the step count, ``_fused_adam_``) without Optimizer.step's Python.
  manual   flat + both gradients by hand (no autograd graph): the critic's TD-loss backward, and
           the actor's through the critic's joint layer to the action, written straight into the
           flat gradient buffers (aten native_layer_norm_backward / threshold_backward, as
           autograd uses).
  act      act_with as one functional actor pass, and ``LeanNormalizer``: a one-observation
           Welford update in place, float32 mean and 1/std refreshed lazily.
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import pstats
import statistics
import sys
import tempfile
import time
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

from pnoise_cli.agents.normalizer import RunningNormalizer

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


class FlatAdam:
    """torch.optim.Adam(fused=True) for one flat tensor, minus Optimizer.step's Python layers
    (hooks, grouping by device and dtype, state lookup: ~160 us a call here against ~20 us for
    the kernel): the same two calls its _fused_adam makes, the same state."""

    def __init__(self, param: torch.Tensor, grad: torch.Tensor, lr: float) -> None:
        self.param, self.grad, self.lr = param, grad, lr
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(param), torch.zeros_like(param)
        self.steps = [torch.zeros((), dtype=torch.float32)]
        self.state = {param: {"step": self.steps[0], "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq}}
        self.param_groups = [{"lr": lr}]  # read by check_patches

    def step(self) -> None:
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(
            [self.param],
            [self.grad],
            [self.exp_avg],
            [self.exp_avg_sq],
            [],
            self.steps,
            lr=self.param_groups[0]["lr"],
            beta1=0.9,
            beta2=0.999,
            weight_decay=0.0,
            eps=1e-8,
            amsgrad=False,
            maximize=False,
        )

    def state_dict(self) -> dict[str, Any]:
        return {"state": {0: dict(self.state[self.param])}, "param_groups": self.param_groups}


def direct_adam(agent: Any) -> None:
    """FlatAdam in place of the two torch.optim.Adam over flat tensors (needs ``flat_params``)."""
    c = agent.config
    for name, lr in (("critic", c.critic_learning_rate), ("actor", c.actor_learning_rate)):
        setattr(agent, f"{name}_optimizer", FlatAdam(agent.flats[name], agent.flat_grads[name], lr))


def manual_update(agent: Any) -> None:
    """The update with hand-written backward passes into the flat gradient buffers (needs
    ``flat_params``). Autograd's per-node bookkeeping is most of the cost for nets this small."""
    c = agent.config
    online, target = Nets(agent.actor, agent.critic), Nets(agent.target_actor, agent.target_critic)
    assert len(online.joint_blocks) == 1, "the hand-written actor backward assumes the action joins last"
    normalize = agent.normalizer
    ln_backward = torch.ops.aten.native_layer_norm_backward
    relu_backward = torch.ops.aten.threshold_backward  # grad where h > 0, else 0: one kernel
    act_dim = agent.act_dim

    def forward_saving(x: torch.Tensor, bl: list[Block], saved: list[Any]) -> torch.Tensor:
        for w, b, g, beta, eps in bl:
            z = F.linear(x, w, b)
            h, mean, rstd = torch.native_layer_norm(z, (w.shape[0],), g, beta, eps)
            saved.append((x, z, h, mean, rstd))
            x = h.relu()
        return x

    def backward_blocks(grad: torch.Tensor, bl: list[Block], saved: list[Any], input_grad: bool) -> Any:
        """``grad`` = dL/d(output of the last block); fills the blocks' .grad, returns dL/d(input)."""
        for i in range(len(bl) - 1, -1, -1):
            w, b, g, beta, _ = bl[i]
            x, z, h, mean, rstd = saved[i]
            grad = relu_backward(grad, h, 0.0)
            grad, d_gain, d_bias = ln_backward(
                grad, z, (w.shape[0],), mean, rstd, g, beta, [True, True, True]
            )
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
            q = F.linear(r2, wo, bo).squeeze(-1)
            d = q - y
            critic_loss = d.square().mean()
            dq = (d * (2.0 / d.numel())).unsqueeze(1)  # (B, 1)
            torch.mm(dq.t(), r2, out=wo.grad)
            torch.sum(dq, 0, out=bo.grad)
            grad = backward_blocks(torch.mm(dq, wo), online.joint_blocks, j_saved, input_grad=True)
            backward_blocks(grad[:, :-act_dim], online.state_blocks, s_saved, input_grad=False)
            self.flat_l2()
            self.critic_optimizer.step()
            # actor: dQ/da through the (updated) critic's joint layer, then the actor's backward
            a_saved: list[Any] = []
            s = forward_saving(obs, online.actor_blocks, a_saved)
            wa, ba = online.actor_out
            pi = F.linear(s, wa, ba).tanh()
            c_saved: list[Any] = []
            joint = torch.cat([run_blocks(obs, online.state_blocks), pi], dim=1)
            r2 = forward_saving(joint, online.joint_blocks, c_saved)
            actor_loss = -F.linear(r2, wo, bo).mean()
            w2, _, g2, beta2, _ = online.joint_blocks[0]
            _, z, h, mean, rstd = c_saved[0]
            grad = relu_backward((wo * (-1.0 / obs.shape[0])).expand(obs.shape[0], -1), h, 0.0)
            grad = ln_backward(grad, z, (w2.shape[0],), mean, rstd, g2, beta2, [True, False, False])[0]
            du = torch.mm(grad, w2[:, -act_dim:]).mul_(1.0 - pi * pi)
            torch.mm(du.t(), s, out=wa.grad)
            torch.sum(du, 0, out=ba.grad)
            backward_blocks(torch.mm(du, wa), online.actor_blocks, a_saved, input_grad=False)
            self.actor_optimizer.step()
            self.soft_update_all()
        return critic_loss, actor_loss

    agent.update = types.MethodType(update, agent)


class LeanNormalizer(RunningNormalizer):
    """RunningNormalizer with a one-observation Welford update in place (pnoise's ``update``
    takes a batch: mean and var of a 1-row array, new arrays each step), the float32 mean and
    1 / std refreshed lazily at the next use, and a multiply instead of a divide."""

    def update(self, batch: np.ndarray) -> None:
        x = np.asarray(batch, dtype=np.float64).reshape(self.mean.shape)
        self.count += 1.0
        delta = x - self.mean
        self.mean += delta / self.count
        self.var *= (self.count - 1.0) / self.count  # = the batch formula with n = 1
        self.var += delta * (x - self.mean) / self.count
        self._stale = True

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        if self._stale:
            self._mean_t = torch.as_tensor(self.mean, dtype=torch.float32)
            self._std_t = torch.as_tensor(np.maximum(np.sqrt(self.var), self.epsilon), dtype=torch.float32)
            self._inv_t = 1.0 / self._std_t
            self._stale = False
        return torch.clamp((obs - self._mean_t) * self._inv_t, -self.clip, self.clip)


def lean_act(agent: Any) -> None:
    """act_with as one functional actor pass, with the LeanNormalizer."""
    assert type(agent.normalizer) is RunningNormalizer, "needs agent.normalize_observations=true"
    agent.normalizer.__class__ = LeanNormalizer
    agent.normalizer.mean = agent.normalizer.mean.copy()  # updated in place from now on
    agent.normalizer.var = agent.normalizer.var.copy()
    agent.normalizer._stale = True
    plans = {id(agent.actor): Nets(agent.actor, agent.critic)}

    def act_with(self: Any, policy: nn.Module, obs: np.ndarray) -> np.ndarray:
        plan = plans.get(id(policy))
        if plan is None:  # a perturbed copy (parameter noise)
            plan = plans[id(policy)] = Nets(policy, self.critic)
        obs_t = torch.from_numpy(np.asarray(obs, dtype=np.float32)).reshape(1, -1)
        with torch.no_grad():
            return actor_forward(plan, self.normalizer(obs_t))[0].numpy()

    agent.act_with = types.MethodType(act_with, agent)


def apply_patches(agent: Any, names: tuple[str, ...]) -> None:
    if "act" in names:
        lean_act(agent)
    if "flat" in names or "manual" in names:
        flat_params(agent)
    if "adam" in names:
        direct_adam(agent)
    if "manual" in names:
        manual_update(agent)
    elif "func" in names or "flat" in names:
        functional_update(agent, flat="flat" in names)


def patcher(*names: str) -> Callable[[Any], None]:
    return lambda trainer: apply_patches(trainer.agent, names)


# --- checks -------------------------------------------------------------------------------------


def filled_agent() -> Any:
    """A fresh DDPG agent (benchmark settings) with 2000 random HalfCheetah transitions and
    target networks moved away from the online ones."""
    import gymnasium as gym

    from pnoise_cli.agents.ddpg import DDPGAgent
    from pnoise_cli.registry import resolve_config

    config = resolve_config("ddpg", "gaussian", "HalfCheetah-v5", {}, 0, {"agent.buffer_size": 5000})
    env = gym.make("HalfCheetah-v5")
    torch.manual_seed(0)
    agent = DDPGAgent(env.observation_space, env.action_space, config.agent, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=0)
    for _ in range(2000):
        action = rng.uniform(-1, 1, agent.act_dim).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        agent.observe(obs, action, float(reward), next_obs, terminated, truncated)
        obs = next_obs
    env.close()
    with torch.no_grad():
        for p in [*agent.target_actor.parameters(), *agent.target_critic.parameters()]:
            p.add_(torch.randn_like(p) * 0.05)
    return agent


def first_moments(agent: Any, which: str) -> dict[str, torch.Tensor]:
    """Adam's exp_avg per parameter name after one step: (1 - beta1) * (grad + L2 term)."""
    module = getattr(agent, which)
    optimizer = getattr(agent, f"{which}_optimizer")
    flats = getattr(agent, "flats", None)
    out = {}
    for name, p in module.named_parameters():
        if flats is None:
            out[name] = optimizer.state[p]["exp_avg"]
        else:
            flat = flats[which]
            offset = (p.data_ptr() - flat.data_ptr()) // p.element_size()
            out[name] = optimizer.state[flat]["exp_avg"][offset : offset + p.numel()].view_as(p)
    return out


def check_patches(variants: list[tuple[str, ...]]) -> dict[str, float]:
    """For each patch set: one update from the same agent state and batch with learning rates 0
    (the networks stay put, so gradients are comparable), then the largest difference to the
    unpatched update in the losses, Adam's first moments (= gradient incl. the critic's L2) and
    the soft-updated target parameters."""

    def freeze(agent: Any) -> Any:
        for opt in (agent.actor_optimizer, agent.critic_optimizer):
            for group in opt.param_groups:
                group["lr"] = 0.0
        return agent

    base = filled_agent()
    batch = base.replay.sample(base.config.batch_size)
    results = {}
    reference = freeze(copy.deepcopy(base))
    ref_losses = reference.update(batch)
    for names in variants:
        agent = copy.deepcopy(base)
        apply_patches(agent, names)  # may replace the optimizers
        freeze(agent)
        losses = agent.update(batch)
        diffs = [abs(float(a) - float(b)) for a, b in zip(losses, ref_losses, strict=True)]
        for which in ("critic", "actor"):
            ref, got = first_moments(reference, which), first_moments(agent, which)
            diffs += [float((ref[k] - got[k]).abs().max()) for k in ref]
        for which in ("target_critic", "target_actor"):
            ref_p = dict(getattr(reference, which).named_parameters())
            diffs += [float((ref_p[k] - p).abs().max()) for k, p in getattr(agent, which).named_parameters()]
        results["+".join(names)] = max(diffs)
    return results


#: Parts of a training step in the profile: (label, file suffix, function name), cumulative time.
PROFILE_PARTS = [
    ("whole step: Trainer.on_train_step + act + env (run_episode)", "pnoise_cli/training.py", "run_episode"),
    ("agent.update (one DDPG update)", "agents/ddpg.py", "update"),
    ("  loss.backward() x2 (autograd)", "torch/_tensor.py", "backward"),
    ("  nn.Module forward calls (update + act)", "nn/modules/module.py", "_wrapped_call_impl"),
    ("  optimizer.step() x2 (fused Adam incl. Python)", "torch/optim/optimizer.py", "wrapper"),
    ("  optimizer.zero_grad() x2", "torch/optim/optimizer.py", "zero_grad"),
    ("  soft target updates (_foreach_lerp_ x2)", "agents/ddpg.py", "soft_update"),
    ("  replay.sample(128)", "agents/replay.py", "sample"),
    ("  normalizer(batch) x2 + act", "agents/normalizer.py", "__call__"),
    ("explorer.select_action (act_with + noise)", "explorers/action_noise.py", "select_action"),
    ("  act_with (actor forward, 1 obs)", "agents/ddpg.py", "act_with"),
    ("env.step (HalfCheetah-v5 + wrappers)", "gymnasium/core.py", "step"),
    ("  mj_step (MuJoCo itself)", "~", "<built-in method mujoco._functions.mj_step>"),
    ("agent.observe (replay.add + normalizer.update)", "agents/ddpg.py", "observe"),
    ("  normalizer.update", "agents/normalizer.py", "update"),
    ("Trainer.log_metrics (every 1000 steps, SQLite, buffered)", "pnoise_cli/training.py", "log_metrics"),
    ("Trainer.close (final checkpoint, writes; after the loop)", "pnoise_cli/training.py", "close"),
]


def profile_summary(stats: pstats.Stats, steps: int) -> str:
    table = stats.stats  # type: ignore[attr-defined]
    total = max(ct for (_, _, name), (_, _, _, ct, _) in table.items() if name == "run_episode")
    lines = [f"{'part':<62} {'us/step':>8} {'share':>6}"]
    for label, suffix, func in PROFILE_PARTS:
        cumulative = [
            ct
            for (file, _, name), (_, _, _, ct, _) in table.items()
            if name == func and file.endswith(suffix)
        ]
        if cumulative:
            ct = max(cumulative)  # the outermost of nested wrappers of the same name
            lines.append(f"{label:<62} {ct / steps * 1e6:8.0f} {ct / total:6.1%}")
    return "\n".join(lines)


def profile(steps: int, top: int = 25) -> str:
    """cProfile of the unpatched Trainer path; updates start at step 128 (one batch)."""
    with tempfile.TemporaryDirectory(prefix="pnoise-profile-") as tmp:

        def early_learning(trainer: Any) -> None:
            trainer.agent.config.learning_starts_steps = trainer.agent.config.batch_size

        run = pnoise_ddpg(Path(tmp), early_learning)
        run(300, 0)  # first-call costs
        profiler = cProfile.Profile()
        profiler.enable()
        done, seconds = run(steps, 1)
        profiler.disable()
    out = io.StringIO()
    out.write(f"cProfile, pnoise ddpg, {done} steps in {seconds:.2f} s under the profiler\n")
    stats = pstats.Stats(profiler, stream=out)
    out.write(profile_summary(stats, done) + "\n")
    stats.sort_stats("tottime").print_stats(top)
    return out.getvalue()


def update_timings(patch_sets: list[tuple[str, ...]], rounds: int = 5, updates: int = 300) -> str:
    """Median microseconds per agent.update and per act_with + normalizer.update, interleaved."""
    base = filled_agent()
    agents = {"baseline": copy.deepcopy(base)}
    for names in patch_sets:
        agents["+".join(names)] = copy.deepcopy(base)
        apply_patches(agents["+".join(names)], names)
    obs = np.random.default_rng(0).normal(size=base.normalizer.mean.shape)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in agents}
    for _ in range(rounds):
        for name, agent in agents.items():
            batch = agent.replay.sample(agent.config.batch_size)
            for _ in range(20):
                agent.update(batch)
            start = time.perf_counter()
            for _ in range(updates):
                agent.update(batch)
            update_us = (time.perf_counter() - start) / updates * 1e6
            start = time.perf_counter()
            for _ in range(updates):
                agent.act_with(agent.actor, obs)
                agent.normalizer.update(obs)
            times[name].append((update_us, (time.perf_counter() - start) / updates * 1e6))
    base_update = statistics.median(u for u, _ in times["baseline"])
    lines = [f"{'patch set':<20} {'update us':>9} {'speedup':>7} {'act+norm us':>11}"]
    for name, values in times.items():
        update_us = statistics.median(u for u, _ in values)
        act_us = statistics.median(a for _, a in values)
        lines.append(f"{name:<20} {update_us:9.0f} {base_update / update_us:6.2f}x {act_us:11.0f}")
    return "\n".join(lines)


PATCH_SETS = {
    ("func",): "func",
    ("flat",): "flat",
    ("flat", "adam"): "flat + FlatAdam",
    ("manual", "adam"): "manual + FlatAdam",
    ("manual", "adam", "act"): "manual + FlatAdam + act",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1200)
    parser.add_argument("--profile-steps", type=int, default=2000, help="0: no profile")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name, error in check_patches(list(PATCH_SETS)).items():
        print(f"check {name}: max |difference| to the unpatched update = {error:.1e}")
        assert error < 1e-6, name
    if args.profile_steps:
        print(profile(args.profile_steps))
    print(update_timings(list(PATCH_SETS)), flush=True)
    with tempfile.TemporaryDirectory(prefix="pnoise-speedups-") as tmp:
        db = Path(tmp)
        variants = [
            Variant("pnoise baseline", pnoise_ddpg(db), "pnoise"),
            Variant("sb3 (same nets, obs norm, L2)", sb3_ddpg(matched=True), "sb3"),
            *[
                Variant(label, pnoise_ddpg(db, patcher(*names)), "info")
                for names, label in PATCH_SETS.items()
            ],
        ]
        run_case(
            f"ddpg-halfcheetah speedups, {args.steps} steps", variants, args.steps, args.repeats, args.warmup
        )


if __name__ == "__main__":
    main()
