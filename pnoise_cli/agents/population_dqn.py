"""DQN for a population: K members' MLP Q-networks trained as one computation (issue #13).

Each member is an ordinary :class:`~pnoise_cli.agents.dqn.DQNAgent` built as a single run builds
it (same seeds, same initialization); :class:`PopulationQ` then moves the flat buffers of all K
(the Q-network, its target, the gradient and Adam's two moments, ``agents/flat.py``) into
tensors with a leading member dimension, (K, P), and makes every member's parameters views of
its row. Whatever a member does on its own (evaluation rollouts, parameter noise perturbing
from its policy, checkpoints) sees its row; what every member does at every step runs once for
all K:

- the TD update of eq. 2.10: one batched forward and the hand-written backward of
  ``DQNAgent.td_gradients`` with ``bmm`` in place of ``mm`` (a member's gradient is the single
  run's), one fused Adam call over the K rows (each row its own step count, as FlatAdam has);
- the greedy action of every member's acting network (its Q-network, or parameter noise's
  perturbed copy theta~ of eq. 4.4), one batched forward on the K observations.

Each member samples its own replay with its own generator, at the moment the single run would
(``MemberDQN.learn``), so the random streams are the single run's; the K batches are then
gathered from one (K, capacity, ...) replay array in one indexing per field.

bmm against torch.func.vmap(grad(loss)) of the single-member loss (K = 16, chain n = 50, 2x16,
batch 32, one thread, this 2-core machine under load, 2026-12-16): 1.45 ms against 3.9 ms per
update of all 16, and vmap's autograd is not the single run's arithmetic bit for bit; bmm is
kept. bmm and the LayerNorm forward on (K, B, H) give each member exactly what ``F.linear`` and
``F.layer_norm`` give it alone; the LayerNorm backward is torch's CPU kernel rewritten over
(K, B, H) (``batched_layer_norm_backward``, ~35 % cheaper than 16 calls), used only where a check
on this machine finds it bit for bit the per-member calls (``layer_norm_backward``, the fallback).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pnoise_cli.agents import batched
from pnoise_cli.agents.dqn import DQNAgent
from pnoise_cli.agents.flat import FlatAdam, bind_keeping_values, count_steps
from pnoise_cli.agents.networks import normalized
from pnoise_cli.agents.placement import Placement

_layer_norm_backward = torch.ops.aten.native_layer_norm_backward
_relu_backward = torch.ops.aten.threshold_backward

#: One ``_fused_adam_`` call: lr, its tensor lists (params, grads, exp_avgs, exp_avg_sqs, the
#: step count of each tensor), the rows of its members' step counts (None: every member's),
#: betas, eps.
AdamGroup = tuple[float, tuple[list[torch.Tensor], ...], torch.Tensor | None, tuple[float, float], float]


class MemberDQN(DQNAgent):
    """A DQN agent trained inside a population: ``learn`` samples its batch from its replay (its
    own generator, as ``DQNAgent.learn`` does) but leaves the update to :class:`PopulationQ`;
    ``act_with`` returns the action the population computed for this member's acting network
    when there is one. Made from a built ``DQNAgent`` by :meth:`adopt` (so its construction, and
    every draw it made, is the single run's)."""

    #: What a member has beyond its single run's agent (``single_run_form`` takes it off).
    MEMBER_ATTRIBUTES = ("pending", "pending_target", "loss_due", "acting")
    #: The class of its single run's agent (``single_run_form`` puts it back).
    SINGLE_RUN_CLASS: type[DQNAgent] = DQNAgent

    pending: np.ndarray | None
    pending_target: bool
    loss_due: bool  # this gradient step's loss is reported (DQNAgent.learn: every 100th)
    acting: tuple[nn.Module, int] | None

    @classmethod
    def adopt(cls, agent: DQNAgent) -> Self:
        assert type(agent) is cls.SINGLE_RUN_CLASS and agent.flat_update, "a population trains on an MLP"
        agent.__class__ = cls
        assert isinstance(agent, cls)
        agent.pending, agent.pending_target, agent.acting = None, False, None
        agent.loss_due = False
        return agent

    def learn(self, global_step: int, completed_episodes: int) -> dict[str, float] | None:
        # DQNAgent.learn's schedule; the update of a sampled batch runs batched, before the
        # explorer or an evaluation sees the parameters (as in the single run).
        c = self.config
        if not self.learning_started(global_step, completed_episodes):
            return None
        if global_step % c.train_frequency == 0:
            self.pending = self.replay.sample_indices(c.batch_size)
            self.gradient_steps += 1
            self.loss_due = self.gradient_steps % 100 == 0
        self.pending_target = global_step % c.target_update_interval == 0
        return None

    def has_pending(self) -> bool:
        return self.pending is not None

    def drop_pending(self) -> None:
        self.pending, self.pending_target = None, False

    def act_with(self, policy: nn.Module, obs: np.ndarray) -> int:
        # No no_grad here (K calls a step, ~1 us each): the precomputed action needs none, and
        # DQNAgent.act_with has its own.
        if self.acting is not None and self.acting[0] is policy:
            action = self.acting[1]
            self.acting = None
            return action
        return super().act_with(policy, obs)


@dataclass(frozen=True)
class Slot:
    """Where one parameter tensor lies in a member's flat buffer."""

    offset: int
    shape: tuple[int, ...]

    def view(self, flat: torch.Tensor) -> torch.Tensor:
        """The tensor for every row of ``flat`` (S, P): (S, *shape)."""
        size = math.prod(self.shape)
        return flat[:, self.offset : self.offset + size].view(flat.shape[0], *self.shape)


@dataclass(frozen=True)
class Layout:
    """The MLP's tensors as slots of the population's rows: hidden blocks (weight, bias, gain,
    shift, eps), then the output layer, at the offsets of the widest member's flat buffer.

    Members may differ in their input width (the chain's N: the thermometer observation of
    length N, thesis 5.1) and so in their first weight, (H, N). Each member's flat buffer is
    right-aligned in its row, so every tensor after the first weight lies at one offset for all
    (batched as before), and the first weight of member i at ``shift(i)``, its own shape."""

    hidden: list[tuple[Slot, Slot, Slot | None, Slot | None, float]]
    output: tuple[Slot, Slot]
    size: int  # a row: the widest member's flat buffer
    inputs: tuple[int, ...]  # each member's input width

    @classmethod
    def of(cls, agents: Sequence[DQNAgent]) -> Layout:
        inputs = tuple(int(a.flat_q_net.hidden_tensors[0][0].shape[1]) for a in agents)
        widest = agents[inputs.index(max(inputs))]
        base = widest._flat["q_net"]

        def slot(t: torch.Tensor) -> Slot:
            return Slot((t.data_ptr() - base.data_ptr()) // t.element_size(), tuple(t.shape))

        q_net = widest.flat_q_net
        hidden = [
            (slot(w), slot(b), None if g is None else slot(g), None if s is None else slot(s), eps)
            for w, b, g, s, eps in q_net.hidden_tensors
        ]
        assert hidden[0][0].offset == 0, "the first weight leads the flat buffer"
        w_out, b_out = q_net.output_tensors
        return cls(hidden, (slot(w_out), slot(b_out)), base.numel(), inputs)

    @property
    def uniform(self) -> bool:
        """Every member has the same input width: all tensors batched."""
        return min(self.inputs) == max(self.inputs)

    def shift(self, member: int) -> int:
        """Where member ``member``'s flat buffer starts in its row."""
        return (max(self.inputs) - self.inputs[member]) * self.hidden[0][0].shape[0]

    def row(self, rows: torch.Tensor, member: int) -> torch.Tensor:
        """Member ``member``'s flat buffer in its row of ``rows`` (a view)."""
        return rows[member, self.shift(member) :]


@dataclass(frozen=True)
class WidthGroup:
    """Rows ``start`` to ``stop`` of a net, members of one input width ``n``: their first weights
    transposed, (G, n, H), a view of their rows as the uniform case's."""

    start: int
    stop: int
    n: int
    shift: int  # where these members' flat buffers start in their rows
    w_t: torch.Tensor


@dataclass(frozen=True)
class Blocks:
    """S members' hidden blocks as (S, ...) views of their rows (S, P), shaped for the batched
    calls: per block the weight transposed (S, in, out), the bias, gain and shift as (S, 1, out).
    Where the members' input widths differ, ``widths`` holds the runs of rows of one width, and
    the first linear is batched per run."""

    hidden: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None, float]]
    weights: list[torch.Tensor]  # the hidden weights untransposed (S, out, in), for the backward
    gains: list[torch.Tensor | None]  # (S, out), as the LayerNorm kernel takes them per member
    shifts: list[torch.Tensor | None]
    widths: list[WidthGroup] | None = None

    @staticmethod
    def views(layout: Layout, flat: torch.Tensor, members: Sequence[int] | None = None) -> dict[str, Any]:
        """The fields of the blocks of the rows ``flat`` (S, P), row j being member
        ``members[j]``'s (default: member j's)."""
        members = range(flat.shape[0]) if members is None else members
        hidden, weights, gains, shifts = [], [], [], []
        for w, b, g, s, eps in layout.hidden:
            # With input widths that differ, the first weight's (widest) slot is only its
            # shape's bound: ``widths`` has the members' own.
            weight = w.view(flat)
            gain, shift = (None, None) if g is None or s is None else (g.view(flat), s.view(flat))
            hidden.append(
                (
                    weight.transpose(1, 2),
                    b.view(flat).unsqueeze(1),
                    None if gain is None else gain.unsqueeze(1),
                    None if shift is None else shift.unsqueeze(1),
                    eps,
                )
            )
            weights.append(weight)
            gains.append(gain)
            shifts.append(shift)
        widths = None if layout.uniform else width_groups(layout, flat, list(members))
        return {"hidden": hidden, "weights": weights, "gains": gains, "shifts": shifts, "widths": widths}

    @classmethod
    def of(cls, layout: Layout, flat: torch.Tensor, members: Sequence[int] | None = None) -> Blocks:
        return cls(**cls.views(layout, flat, members))


@dataclass(frozen=True, kw_only=True)
class Net(Blocks):
    """S members' MLPs: their hidden blocks (``Blocks``), then the output layer likewise."""

    output: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # W^T, b, W

    @classmethod
    def of(cls, layout: Layout, flat: torch.Tensor, members: Sequence[int] | None = None) -> Net:
        """The net of the rows ``flat`` (S, P), row j being member ``members[j]``'s (default:
        member j's)."""
        w_out = layout.output[0].view(flat)
        output = (w_out.transpose(1, 2), layout.output[1].view(flat).unsqueeze(1), w_out)
        return cls(**cls.views(layout, flat, members), output=output)


def width_groups(layout: Layout, flat: torch.Tensor, members: list[int]) -> list[WidthGroup]:
    """The runs of consecutive rows of ``flat`` whose members have one input width."""
    out = layout.hidden[0][0].shape[0]
    groups = []
    start = 0
    for stop in range(1, len(members) + 1):
        n = layout.inputs[members[start]]
        if stop == len(members) or layout.inputs[members[stop]] != n:
            shift = layout.shift(members[start])
            weight = flat[start:stop, shift : shift + out * n].view(stop - start, out, n)
            groups.append(WidthGroup(start, stop, n, shift, weight.transpose(1, 2)))
            start = stop
    return groups


def group_input(group: WidthGroup, x: torch.Tensor) -> torch.Tensor:
    """The group's rows of ``x`` (S, B, widest) at their own width, contiguous as the single
    runs' inputs are."""
    return x[group.start : group.stop, :, : group.n].contiguous()


def first_linear(net: Blocks, x: torch.Tensor) -> torch.Tensor:
    """The first block's linear output (S, B, H): one ``baddbmm`` where the input widths agree,
    else one per run of rows of one width (``Blocks.widths``)."""
    w_t, b = net.hidden[0][0], net.hidden[0][1]
    if net.widths is None:
        return torch.baddbmm(b, x, w_t)
    parts = [torch.baddbmm(b[g.start : g.stop], group_input(g, x), g.w_t) for g in net.widths]
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def batched_blocks(
    net: Blocks, x: torch.Tensor, saved: list[tuple[torch.Tensor, ...]] | None = None
) -> torch.Tensor:
    """The hidden blocks of eq. 4.5 (Linear -> LayerNorm -> ReLU) of S members at once on ``x``
    (S, B, in), as bmm: bit for bit what ``F.linear`` and ``F.layer_norm`` give each member;
    with ``saved``, what the backward needs (block input, linear output, mean, 1/std, ReLU
    input)."""
    for block, (w_t, b, gain, shift, eps) in enumerate(net.hidden):
        z = first_linear(net, x) if block == 0 else torch.baddbmm(b, x, w_t)
        if gain is None or shift is None:
            mean, rstd, pre = z, z, z
        else:
            # Per-member gain and shift: normalize without them, then scale and shift.
            normed, mean, rstd = normalized(z, eps)
            pre = torch.addcmul(shift, normed, gain)
        if saved is not None:
            saved.append((x, z, mean, rstd, pre))
        x = torch.relu(pre)
    return x


def batched_forward(
    net: Net, x: torch.Tensor, saved: list[tuple[torch.Tensor, ...]] | None = None
) -> torch.Tensor:
    """Q(x) of S members at once: ``x`` (S, B, in) -> (S, B, A), the hidden blocks
    (``batched_blocks``) then the output layer."""
    return batched_forward_and_hidden(net, x, saved)[0]


def batched_forward_and_hidden(
    net: Net, x: torch.Tensor, saved: list[tuple[torch.Tensor, ...]] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``batched_forward`` and the last hidden block's output, which the backward reads (the
    output weight's gradient)."""
    hidden = batched_blocks(net, x, saved)
    return torch.baddbmm(net.output[1], hidden, net.output[0]), hidden


def backward_hidden(
    slots: list[tuple[Slot, Slot, Slot | None, Slot | None, float]],
    net: Blocks,
    saved: list[tuple[torch.Tensor, ...]],
    grad: torch.Tensor,
    by_offset: dict[int, torch.Tensor],
    first_grads: list[torch.Tensor],
    lanes_of: Callable[[torch.Tensor], int | None],
) -> None:
    """``flat.backward_blocks`` per member, batched: back through the hidden blocks ``net``
    (laid out at ``slots``) from ``grad`` = dL/d(their output), (S, B, H); each parameter's
    gradient goes into ``by_offset`` at its slot's offset. Where the input widths differ the
    first weight's are not among them but in ``first_grads``, one (G, H, n) per run of rows of
    one width (``Blocks.widths``). ``lanes_of(z)``: the lanes of the batched LayerNorm backward
    where it is exact on ``z``, else None (the per-member kernel calls)."""
    for i in range(len(slots) - 1, -1, -1):
        w_slot, b_slot, g_slot, s_slot, _ = slots[i]
        x, z, mean, rstd, pre = saved[i]
        grad = _relu_backward(grad, pre, 0.0)
        gain, shift = net.gains[i], net.shifts[i]
        if g_slot is not None and s_slot is not None and gain is not None and shift is not None:
            lanes = lanes_of(z)
            grad, by_offset[g_slot.offset], by_offset[s_slot.offset] = (
                layer_norm_backward(grad, z, mean, rstd, gain, shift)
                if lanes is None
                else batched_layer_norm_backward(grad, z, mean, rstd, gain, lanes)
            )
        if i == 0 and net.widths is not None:
            first_grads += [
                torch.bmm(grad[g.start : g.stop].transpose(1, 2), group_input(g, x)) for g in net.widths
            ]
        else:
            by_offset[w_slot.offset] = torch.bmm(grad.transpose(1, 2), x)
        by_offset[b_slot.offset] = grad.sum(dim=1)
        if i:
            grad = torch.bmm(grad, net.weights[i])


class PopulationRows:
    """What the DQN and Bootstrapped DQN populations share: the K members' flat buffers (the
    Q-network, its target, the gradient and Adam's two moments) as rows of (K, P) tensors laid
    out by ``layout`` (right-aligned, ``Layout``), every member's parameters views of its row;
    the replay; the update's schedule (the batches the learners sampled, then the target copies
    due) and Adam over the learners' rows. ``gradient_step`` is the agent's own.

    ``device`` None: those tensors are the members' own rows (on the CPU), and each member's
    arithmetic is its single run's. A device (a GPU): the batched computation runs on
    copies there (``placement.Placement``), every call batched, and the members' rows are brought
    up to date where a member's own code reads them (``to_host`` before its checkpoints,
    ``pull_params`` after each update where parameter noise reads the Q-network)."""

    def __init__(
        self, members: Sequence[MemberDQN], layout: Layout, device: torch.device | None = None
    ) -> None:
        assert members, "a population has members"
        self.members = members
        self.rows = layout
        self.placement = placement = Placement(device)
        self.device = placement.device
        k = len(members)
        # Q-networks and targets in one (2K, P) tensor: with every member learning, the
        # forward on s (Q-network) and on s' (target) can be one batched pass.
        # Each member's buffers right-aligned in their rows (``Layout``); the rest stays zero.
        both = torch.zeros(2 * k, layout.size)
        params, target = both[:k], both[k:]
        grad, exp_avg, exp_avg_sq = (torch.zeros_like(params) for _ in range(3))
        # Adam's step counts as one (K,) tensor, each member's FlatAdam.step_count a 0-d view of
        # its element (``flat.count_steps``).
        step_counts = torch.zeros(k)
        self.huber = members[0].config.loss == "huber"
        for i, m in enumerate(members):
            adam = flat_adam(m)
            layout.row(params, i).copy_(m._flat["q_net"])
            layout.row(target, i).copy_(m._flat["target_net"])
            layout.row(exp_avg, i).copy_(adam.exp_avg)
            layout.row(exp_avg_sq, i).copy_(adam.exp_avg_sq)
            m._flat = {"q_net": layout.row(params, i), "target_net": layout.row(target, i)}
            m._grad = layout.row(grad, i)
            # The very views the agent holds, as in a single run (where the optimizer's param is
            # the agent's flat buffer): a resume checkpoint has the same sharing.
            adam.rebind(
                m._flat["q_net"],
                m._grad,
                layout.row(exp_avg, i),
                layout.row(exp_avg_sq, i),
                step_counts[i],
            )
            m._bind()
        self.host_params = params
        self.both = placement.placed(both)
        self.params, self.target = self.both[:k], self.both[k:]
        self.grad = placement.placed(grad)
        self.exp_avg = placement.placed(exp_avg)
        self.exp_avg_sq = placement.placed(exp_avg_sq)
        self.step_counts = placement.placed(step_counts)
        self.gammas = torch.tensor([m.config.gamma for m in members], dtype=torch.float32, device=self.device)
        self.replay = PopulationReplay(members)
        self._adam_groups: dict[tuple[int, ...], list[AdamGroup]] = {}

    @torch.no_grad()
    def update(self, learners: list[int]) -> torch.Tensor | None:
        """One gradient step for each member in ``learners`` on the batch it sampled
        (``MemberDQN.pending``), then the hard target copies due; returns the learners' losses
        where one of them reports its loss (None otherwise)."""
        losses = None
        self.placement.changed()
        if learners:
            indices = []
            loss_due = False
            for i in learners:
                member = self.members[i]
                pending = member.pending
                assert pending is not None, "a learner has sampled its batch"
                indices.append(pending)
                member.pending = None
                loss_due = loss_due or member.loss_due
            # The loss itself only where a learner reports it (its gradient does not need it).
            batch = self.replay.gather(learners, np.stack(indices)).to(self.device)
            losses = self.gradient_step(learners, batch, loss_due)
        for i, m in enumerate(self.members):
            if m.pending_target:
                # "update the target network every 100 timesteps" (thesis 5.1.1)
                self.target[i].copy_(self.params[i])
                m.pending_target = False
        return losses

    def gradient_step(
        self, learners: list[int], batch: Gathered, with_loss: bool = True
    ) -> torch.Tensor | None:
        """The learners' gradients into their rows of ``grad``, then ``adam_step``; their losses
        if ``with_loss``."""
        raise NotImplementedError

    def adam_step(self, learners: list[int]) -> None:
        """FlatAdam's step (torch's fused Adam kernel) on each learner's row, as its single run
        calls it (one call over the buffer, or one per parameter's slice), one call per learning
        rate for all of them; each member keeps its own step count."""
        groups = self._adam_groups.get(tuple(learners))
        if groups is None:
            groups = self._adam_groups[tuple(learners)] = self.adam_groups(learners)
        for lr, (params, grads, exp_avgs, exp_avg_sqs, steps), rows, (beta1, beta2), eps in groups:
            count_steps(self.step_counts, rows)
            torch._fused_adam_(
                params,
                grads,
                exp_avgs,
                exp_avg_sqs,
                [],
                steps,
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=eps,
                amsgrad=False,
                maximize=False,
            )

    def adam_groups(self, learners: list[int]) -> list[AdamGroup]:
        """Per learning rate, the learners' tensors as ``_fused_adam_`` takes them (each member's
        ``FlatAdam.tensor_lists``, its step count once per tensor) and the rows of their step
        counts (to count them); kept per set of learners: the lists cost more to build than the
        kernel takes."""
        by_lr: dict[float, list[int]] = {}
        for i in learners:
            by_lr.setdefault(flat_adam(self.members[i]).lr, []).append(i)
        groups: list[AdamGroup] = []
        for lr, rows in by_lr.items():
            lists: tuple[list[torch.Tensor], ...] = ([], [], [], [], [])
            for i in rows:
                adam = flat_adam(self.members[i])
                parts = self.adam_tensors(i, adam.sizes)
                for field in range(4):
                    lists[field].extend(parts[field])
                lists[4].extend([self.step_counts[i]] * len(parts[0]))
            every = len(rows) == len(self.members)
            first = flat_adam(self.members[rows[0]])
            index = None if every else self.placement.index(rows)
            groups.append((lr, lists, index, first.betas, first.eps))
        return groups

    def adam_tensors(self, i: int, sizes: list[int] | None) -> list[list[torch.Tensor]]:
        """Member ``i``'s ``FlatAdam.tensor_lists`` in the batched tensors: its rows of the
        Q-networks, gradients and moments, whole or split into its parameters (``sizes``);
        without a device, the very views its optimizer holds."""
        rows = [self.rows.row(t, i) for t in (self.params, self.grad, self.exp_avg, self.exp_avg_sq)]
        return [[row] if sizes is None else list(row.split(sizes)) for row in rows]

    def to_host(self) -> None:
        """The members' rows brought up to date (``Placement.to_host``)."""
        self.placement.to_host()

    def pull_params(self) -> None:
        """The members' Q-networks alone brought up to date (what parameter noise reads)."""
        self.placement.pull(self.host_params, self.params)


class PopulationQ(PopulationRows):
    """The K members' Q-networks, targets, gradients and Adam states as (K, P) tensors."""

    #: False: the LayerNorm backward per member always (the reference the tests compare with).
    batched_layer_norm = True

    def __init__(self, members: list[MemberDQN], device: torch.device | None = None) -> None:
        self.layout = layout = Layout.of(members)
        super().__init__(members, layout, device)
        k = len(members)
        self.q_net = Net.of(layout, self.params)
        self.target_net = Net.of(layout, self.target)
        # s on the Q-networks and s' on the targets as one pass (``gradient_step``).
        self.both_net = Net.of(layout, self.both, [*range(k), *range(k)])

    # -- acting -----------------------------------------------------------------------------

    def bind_policy(self, index: int, module: nn.Module, rows: torch.Tensor) -> None:
        """Make ``module`` (a copy of member ``index``'s policy, e.g. parameter noise's acting
        copy) a view of ``rows[index]``, keeping its values, so that it is evaluated batched."""
        bind_keeping_values(module, self.members[index]._names, self.layout.row(rows, index))

    @torch.no_grad()
    def greedy(self, net: Net, obs: torch.Tensor) -> list[int]:
        """argmax_a Q(s, a) (eq. 2.9) of each member's network in ``net`` on its observation
        ``obs`` (K, in)."""
        return batched_forward(net, obs.unsqueeze(1))[:, 0].argmax(dim=1).tolist()

    # -- learning ---------------------------------------------------------------------------

    def gradient_step(
        self, learners: list[int], batch: Gathered, with_loss: bool = True
    ) -> torch.Tensor | None:
        """``DQNAgent.td_gradients`` and FlatAdam's step for each learner, batched; the
        learners' losses if ``with_loss``."""
        obs, actions, rewards, next_obs, dones = batch.fields
        s = len(learners)
        saved: list[tuple[torch.Tensor, ...]] = []
        if s == len(self.members):
            q_net, gammas = self.q_net, self.gammas
            # s on the Q-networks and s' on the targets as one pass over 2K networks; the
            # backward takes the Q-networks' half of what it saved.
            both, hidden = batched_forward_and_hidden(
                self.both_net, batch.obs_pairs.view(2 * s, *obs.shape[1:]), saved
            )
            saved = [tuple(t[:s] for t in block) for block in saved]
            q_all, next_q = both[:s], both[s:].amax(dim=2)  # max's values, without indices
            hidden = hidden[:s]
        else:
            rows = self.placement.index(learners)
            q_net = Net.of(self.layout, self.params.index_select(0, rows), learners)
            target_net = Net.of(self.layout, self.target.index_select(0, rows), learners)
            gammas = self.gammas.index_select(0, rows)
            q_all, hidden = batched_forward_and_hidden(q_net, obs, saved)
            next_q = batched_forward(target_net, next_obs).amax(dim=2)
        q = q_all.gather(2, actions.unsqueeze(2)).squeeze(2)  # (S, B)
        td_target = rewards + gammas.unsqueeze(1) * (1.0 - dones) * next_q
        error = q - td_target
        n = error.shape[1]
        loss = None
        if self.huber:
            if with_loss:
                loss = F.smooth_l1_loss(q, td_target, reduction="none").mean(dim=1)
            d_q = error.clamp(-1.0, 1.0).mul_(1.0 / n)  # smooth_l1' (beta 1), then the mean
        else:
            if with_loss:
                loss = error.square().mean(dim=1)
            d_q = error * (2.0 / n)
        d_out = torch.zeros_like(q_all).scatter_(2, actions.unsqueeze(2), d_q.unsqueeze(2))
        first_grads: list[torch.Tensor] = []
        grads = [g.reshape(g.shape[0], -1) for g in self.backward(q_net, saved, hidden, d_out, first_grads)]
        every = len(learners) == len(self.members)
        write_gradients(self.grad, grads, first_grads, q_net.widths, None if every else rows)
        self.adam_step(learners)
        return loss

    def backward(
        self,
        net: Net,
        saved: list[tuple[torch.Tensor, ...]],
        hidden: torch.Tensor,
        d_out: torch.Tensor,
        first_grads: list[torch.Tensor],
    ) -> list[torch.Tensor]:
        """The gradients of ``DQNAgent.td_gradients`` (``flat.backward_blocks``), per member, in
        flat-buffer order, from dL/dQ ``d_out`` (S, B, A) and the last hidden block's output
        ``hidden``. Where the input widths differ the first weight's are not among them but in
        ``first_grads``, one (G, H, n) per run of rows of one width (``Net.widths``)."""
        layout = self.layout
        by_offset: dict[int, torch.Tensor] = {
            layout.output[0].offset: torch.bmm(d_out.transpose(1, 2), hidden),
            layout.output[1].offset: d_out.sum(dim=1),
        }
        grad = torch.bmm(d_out, net.output[2])
        backward_hidden(layout.hidden, net, saved, grad, by_offset, first_grads, self.layer_norm_lanes)
        return [by_offset[offset] for offset in sorted(by_offset)]

    def layer_norm_lanes(self, z: torch.Tensor) -> int | None:
        return layer_norm_lanes(z) if self.batched_layer_norm else None


def layer_norm_backward(
    grad: torch.Tensor,
    z: torch.Tensor,
    mean: torch.Tensor,
    rstd: torch.Tensor,
    gain: torch.Tensor,
    shift: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """dL/dz, dL/dgain, dL/dshift of each member's LayerNorm (eq. 4.5): torch's kernel once per
    member, as the single run calls it (the exact reference of :func:`batched_layer_norm_backward`,
    and the path wherever that one is not verified exact). One call for all members with the
    gain folded into the incoming gradient differs from it in the last bits (the kernel's own
    order of products and sums), and a ReLU's kink turns such a bit into a different run
    (measured: 1 of 16 members off by 1e-2 after 300 updates)."""
    d_z, d_gain, d_shift = batched.layer_norm_backward(grad, z, mean, rstd, gain, shift, True)
    assert d_gain is not None and d_shift is not None
    return d_z, d_gain, d_shift


#: Members from which the batched LayerNorm backward is the cheaper one (2x16 chain networks,
#: batch 32, one thread, 2026-12-16: per layer 28 us against 68 us for 2 members, 87 against
#: 75 for 8, 161 against 91 for 16; its ~45 calls cost ~65 us whatever K).
BATCHED_LAYER_NORM_FROM = 8

#: Lanes of torch's CPU vector type for float32 by the kernels' dispatch level: the width of the
#: horizontal sums in the LayerNorm backward kernel (``vec_reduce_all``).
_LANES = {"AVX512": 16, "AVX2": 8}


def kernel_lanes() -> int | None:
    """The float32 lanes torch's CPU kernels run with here; None where unknown."""
    return _LANES.get(torch.backends.cpu.get_cpu_capability())


def batched_layer_norm_backward(
    grad: torch.Tensor,
    z: torch.Tensor,
    mean: torch.Tensor,
    rstd: torch.Tensor,
    gain: torch.Tensor,
    lanes: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`layer_norm_backward` for all S members at once, operation for operation the CPU
    kernel's (aten/src/ATen/native/cpu/layer_norm_kernel.cpp, ``layer_norm_backward_frame``,
    float32, its multiply-adds contracted to FMAs, which ``torch.addcmul`` is too):

    - per row, ds = sum_j dy x gain and db = sum_j dy gain: the row's vectors of ``lanes``
      added in order, then the butterfly of ``vec_reduce_all`` over the lanes (H a multiple of
      ``lanes``: the chain's 2x16 networks are one vector per row on AVX512 and two on AVX2,
      where this order was found exact too, 2026-12-18; wherever the check below finds it is
      not, the per-member calls run);
    - b = fma(db, mean, -ds) a^3 / H, c = fma(-b, mean, -db a / H) and
      dz = fma(b, z, a dy gain) + c, with a = 1/std;
    - dgain_j and dshift_j: fma-accumulated over the rows in order, dy fma(a, z, -a mean): the
      kernel itself does that, on the S members side by side as one (B, S H) LayerNorm whose
      input is the normalized fma(a, z, -a mean) (mean 0, 1/std 1: the same products).

    Bit for bit the per-member calls only where :func:`batched_layer_norm_exact` says so (it
    checks this machine's kernel); ``grad``, ``z``: (S, B, H); ``mean``, ``rstd``: (S, B, 1)."""
    s, n, h = z.shape
    g = gain.unsqueeze(1)
    assert h % lanes == 0, "whole vectors per row: the case reproduced (and checked) here"
    terms = torch.empty(2, s, n, h)  # ds's and db's terms: (grad z) g and grad g
    torch.mul(grad, z, out=terms[0]).mul_(g)
    torch.mul(grad, g, out=terms[1])
    acc = terms[..., :lanes]
    for start in range(lanes, h, lanes):  # the row's vectors added in order, then the butterfly
        acc = acc + terms[..., start : start + lanes]
    width = lanes
    while width > 1:
        width //= 2
        acc = acc[..., :width] + acc[..., width : 2 * width]
    ds, db = acc
    scale = 1.0 / h
    b = torch.addcmul(-ds, db, mean).mul_(rstd).mul_(rstd).mul_(rstd).mul_(scale)
    c = torch.addcmul(db.mul(rstd).mul_(scale).neg_(), -b, mean)
    d_z = torch.addcmul((rstd * grad).mul_(g), b, z).add_(c)
    normed = torch.addcmul(-rstd * mean, rstd, z)
    rows = (n, s * h)
    zero_mean, unit_rstd, unit_gain, zero_shift = _constants(n, s * h)
    _, d_gain, d_shift = _layer_norm_backward(
        grad.transpose(0, 1).reshape(rows),
        normed.transpose(0, 1).reshape(rows),
        (s * h,),
        zero_mean,
        unit_rstd,
        unit_gain,
        zero_shift,
        [False, True, True],
    )
    return d_z, d_gain.view(s, h), d_shift.view(s, h)


_CONSTANTS: dict[tuple[int, int], tuple[torch.Tensor, ...]] = {}


def _constants(rows: int, width: int) -> tuple[torch.Tensor, ...]:
    """Mean 0, 1/std 1 per row, gain 1 and shift 0 per column (read only), made once per shape."""
    key = (rows, width)
    if key not in _CONSTANTS:
        _CONSTANTS[key] = (torch.zeros(rows), torch.ones(rows), torch.ones(width), torch.zeros(width))
    return _CONSTANTS[key]


_EXACT: dict[tuple[int, int, int], bool] = {}


def batched_layer_norm_exact(members: int, batch: int, width: int, trials: int = 8) -> bool:
    """Whether :func:`batched_layer_norm_backward` gives, on this machine and shape (on CPU),
    exactly what the per-member kernel calls give: checked once per shape on random inputs from
    a private generator (the members' streams are not touched)."""
    key = (members, batch, width)
    if key not in _EXACT:
        _EXACT[key] = _check_exact(members, batch, width, trials)
    return _EXACT[key]


def _check_exact(members: int, batch: int, width: int, trials: int) -> bool:
    lanes = kernel_lanes()
    if lanes is None or width % lanes:
        return False
    rng = torch.Generator().manual_seed(0)
    for _ in range(trials):
        z = torch.randn(members, batch, width, generator=rng) * 3
        gain = 1 + 0.3 * torch.randn(members, width, generator=rng)
        shift = 0.1 * torch.randn(members, width, generator=rng)
        grad = torch.randn(members, batch, width, generator=rng) * 0.01
        _, mean, rstd = normalized(z, 1e-5)
        reference = layer_norm_backward(grad, z, mean, rstd, gain, shift)
        batched = batched_layer_norm_backward(grad, z, mean, rstd, gain, lanes)
        if not all(torch.equal(x, y) for x, y in zip(reference, batched, strict=True)):
            return False
    return True


def layer_norm_lanes(z: torch.Tensor) -> int | None:
    """The lanes for :func:`batched_layer_norm_backward` on ``z`` (S, B, H) where it is verified
    exact here (CPU, this kernel, this shape), else None: the per-member calls."""
    if z.device.type != "cpu" or z.shape[0] < BATCHED_LAYER_NORM_FROM:
        return None
    return kernel_lanes() if batched_layer_norm_exact(*z.shape) else None


def write_gradients(
    grad: torch.Tensor,
    grads: list[torch.Tensor],
    first_grads: list[torch.Tensor],
    widths: list[WidthGroup] | None,
    rows: torch.Tensor | None,
) -> None:
    """Put the learners' gradients into their rows of ``grad`` (K, P): ``grads`` (S, n_i) in
    flat-buffer order, every tensor but the first weight's where the input widths differ (those
    are in ``first_grads``, one per run of rows of one width); ``rows``: the learners' rows,
    None for every member."""
    if widths is None:
        if rows is None:
            torch.cat(grads, dim=1, out=grad)
        else:
            grad.index_copy_(0, rows, torch.cat(grads, dim=1))
        return
    # Right-aligned rows: the tensors after the first weight at one offset for all, each run of
    # one width's first weights where their buffers put them.
    tail = torch.cat(grads, dim=1)
    tail_rows = grad[:, grad.shape[1] - tail.shape[1] :]
    parts = [(tail_rows, tail, 0, tail.shape[0])]
    parts += [
        (grad[:, g.shift : g.shift + first[0].numel()], first, g.start, g.stop)
        for g, first in zip(widths, first_grads, strict=True)
    ]
    for dest, values, start, stop in parts:
        if rows is None:
            dest[start:stop].copy_(values.reshape(stop - start, -1))
        else:
            dest.index_copy_(0, rows[start:stop], values.reshape(stop - start, -1))


def flat_adam(member: DQNAgent) -> FlatAdam:
    assert isinstance(member.optimizer, FlatAdam), "a population trains DQN on the flat path"
    return member.optimizer


class PopulationReplay:
    """The members' replay memories as one array per group of fields with a leading member
    dimension; each member's ``ReplayBuffer`` writes into (and samples indices from) its own,
    contiguous, row."""

    #: Fields of one shape and dtype share an array (field, member, slot, ...), so that one
    #: index_select gathers the group for every learner (each call costs ~25 us here).
    GROUPS = (("obs", "next_obs"), ("actions",), ("rewards", "dones"))
    FIELDS = ("obs", "actions", "rewards", "next_obs", "dones")

    def __init__(self, members: Sequence[DQNAgent]) -> None:
        first = members[0].replay
        assert all(m.replay.capacity == first.capacity for m in members), "one replay size"
        assert len({m.replay.masks is None for m in members}) == 1, "all members store masks, or none"
        #: Bootstrapped DQN's bootstrap masks (one per head and transition) are a group of their own.
        self.groups = self.GROUPS if first.masks is None else (*self.GROUPS, ("masks",))
        self.capacity = first.capacity
        self.arrays: dict[str, np.ndarray] = {}
        self.flat: list[torch.Tensor] = []
        for group in self.groups:
            # The widest member's shape: narrower observations (the chain's N) fill the front of
            # their slots, and each member's buffer is a view of its own part.
            template = max((getattr(m.replay, group[0]) for m in members), key=lambda a: a.shape)
            assert all(getattr(first, name).dtype == template.dtype for name in group), group
            array = np.zeros((len(group), len(members), *template.shape), template.dtype)
            for f, name in enumerate(group):
                for i, m in enumerate(members):
                    size = m.replay.size
                    own = getattr(m.replay, name)
                    index: tuple[int | slice, ...] = (
                        f,
                        i,
                        slice(None),
                        *(slice(0, n) for n in own.shape[1:]),
                    )
                    part = array[index]
                    part[:size] = own[:size]
                    setattr(m.replay, name, part)
                self.arrays[name] = array[f]
            # The same memory as (fields, K * capacity, ...): rows of member i start at i * capacity.
            self.flat.append(torch.from_numpy(array.reshape(len(group), -1, *template.shape[1:])))

    @property
    def fields(self) -> tuple[str, ...]:
        """The members' replay fields held here (``detach`` copies them back out)."""
        return tuple(name for group in self.groups for name in group)

    def gather(self, learners: list[int], indices: np.ndarray) -> Gathered:
        """The learners' batches, (S, B, ...) per field (``FIELDS`` order, then the masks where
        there are), one indexing per group."""
        rows = np.asarray(learners, dtype=np.int64)[:, None] * self.capacity
        flat = torch.from_numpy((rows + indices).reshape(-1))
        shape = indices.shape
        fields: dict[str, torch.Tensor] = {}
        pairs = []
        for group, array in zip(self.groups, self.flat, strict=True):
            picked = array.index_select(1, flat)
            pairs.append(picked)
            for f, name in enumerate(group):
                fields[name] = picked[f].view(*shape, *array.shape[2:])
        return Gathered(tuple(fields[name] for name in self.FIELDS), pairs[0], fields.get("masks"))


@dataclass(frozen=True)
class Gathered:
    """The learners' batches: ``fields`` (obs, actions, rewards, next_obs, dones), (S, B, ...)
    each, ``obs_pairs``, obs and next_obs as one (2, S B, obs_dim) tensor, and Bootstrapped DQN's
    masks (S, B, heads) where the replays hold them."""

    fields: tuple[torch.Tensor, ...]
    obs_pairs: torch.Tensor
    masks: torch.Tensor | None = None

    def to(self, device: torch.device) -> Gathered:
        """The batches on ``device`` (themselves where they are: on the CPU)."""
        if device.type == "cpu":
            return self
        # obs and next_obs are views of obs_pairs: one copy moves both.
        obs, actions, rewards, _, dones = self.fields
        pairs = self.obs_pairs.to(device)
        fields = (pairs[0].view(obs.shape), actions.to(device), rewards.to(device), pairs[1].view(obs.shape))
        masks = None if self.masks is None else self.masks.to(device)
        return Gathered((*fields, dones.to(device)), pairs, masks)
