"""The agent table: each agent with its config, its factory and where it runs. Every entry is
declared once, complete, with the variants it uses on particular env families."""

from __future__ import annotations

from pnoise_cli.agents.atari import AtariDQNAgent, PolicyHeadDQNAgent
from pnoise_cli.agents.bootstrapped_dqn import BootstrappedDQNAgent
from pnoise_cli.agents.ddpg import DDPGAgent
from pnoise_cli.agents.dqn import DQNAgent
from pnoise_cli.agents.her import GoalDDPGAgent
from pnoise_cli.config.agents import (
    AtariDQNConfig,
    BootstrappedDQNConfig,
    DDPGConfig,
    DQNConfig,
    FetchDDPGConfig,
    HERBaselinesConfig,
    HERConfig,
    HERReferenceConfig,
    SparseDDPGConfig,
)
from pnoise_cli.registry.specs import AgentSpec

AGENTS: dict[str, AgentSpec] = {
    "dqn": AgentSpec(
        "dqn",
        "DQN with an MLP Q-network and LayerNorm (thesis 2.3.1, 5.1.1); on Atari the Nature CNN (5.2.2)",
        "discrete",
        DQNConfig,
        DQNAgent,
        # On Atari: the Nature CNN with LayerNorm in its FC part (thesis 5.2.2, Table 5.1).
        family_variants={"atari": (AtariDQNConfig, AtariDQNAgent)},
    ),
    "bootstrapped-dqn": AgentSpec(
        "bootstrapped-dqn",
        "Bootstrapped DQN: K heads, Bernoulli masks, one head per episode, majority vote at eval",
        "discrete",
        BootstrappedDQNConfig,
        BootstrappedDQNAgent,
    ),
    "ddpg": AgentSpec(
        "ddpg",
        "DDPG, 2x64 actor and critic with LayerNorm, observation normalization (thesis 5.3.2)",
        "continuous",
        DDPGConfig,
        DDPGAgent,
        # On Fetch, the same goal-conditioned agent as `her` without relabelling (thesis 5.4's
        # "DDPG"): Table 5.4's setup, replay_strategy "none", no action penalty. On the sparse
        # tasks, Table 5.3 without the critic's L2, which empties the critic before any reward.
        family_variants={
            "fetch": (FetchDDPGConfig, GoalDDPGAgent),
            "sparse": (SparseDDPGConfig, DDPGAgent),
        },
    ),
    "dqn-policy-head": AgentSpec(
        "dqn-policy-head",
        "Atari DQN with a separate softmax policy head on the conv torso; rollouts use it (thesis 5.2.2)",
        "discrete",
        AtariDQNConfig,
        PolicyHeadDQNAgent,
        families=("atari",),
    ),
    "her": AgentSpec(
        "her",
        "DDPG + Hindsight Experience Replay ('future', 4:1), goal-conditioned, 3x64 LayerNorm (thesis 5.4)",
        "continuous",
        HERConfig,
        GoalDDPGAgent,
        families=("fetch",),
    ),
    "her-baselines": AgentSpec(
        "her-baselines",
        "HER with openai/baselines' schedule: 40 updates of batch 256 per 100 transitions, polyak 0.95",
        "continuous",
        HERBaselinesConfig,
        GoalDDPGAgent,
        families=("fetch",),
    ),
    "her-reference": AgentSpec(
        "her-reference",
        "her-baselines with the reference's 3x256 nets; eps-gaussian explores as the reference (30 %, 0.2), "
        "param with its 30 % random actions and delta 0.2",
        "continuous",
        HERReferenceConfig,
        GoalDDPGAgent,
        families=("fetch",),
        explorer_defaults={
            # openai/baselines her (experiment/config.py): random_eps 0.3, noise_eps 0.2.
            "eps-gaussian": {"eps": 0.3, "sigma": 0.2},
            # Parameter noise in the reference's place: its random actions, and delta := its
            # noise_eps (thesis 4.3.2: delta = the matched action noise's sigma). With these (and
            # Fetch's sigma0) Push learned on 2 of 2 seeds; pure parameter noise at delta 0.1 stayed
            # at the base rate to 400 000 steps (docs/results/fetch.md).
            "param": {"eps": 0.3, "delta": 0.2},
        },
    ),
}
