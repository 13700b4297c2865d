"""Does a DDPG + parameter-noise run's unperturbed actor reach a sparse goal that its perturbed
copies reach (issue #11 item 7)? At each stored policy checkpoint of a run: the share of
episodes that reach the goal (return > 0) for the unperturbed actor, for fresh perturbations
of it at the sigma the run had at that step (eq. 4.4, a new draw per episode, as in training),
and for perturbations of the run's *initial* actor (its step-0 weights and normalizer, rebuilt
from the seed) at the same sigma: what consistent perturbations find with nothing learned.

    python docs/results/scripts/perturbed_vs_greedy.py DB RUN_ID [--episodes 20]
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch
from actor_saturation import loaded_checkpoints, stored_run  # this folder's script
from sqlalchemy import select

from pnoise_cli.agents.base import Agent
from pnoise_cli.explorers.param_noise import AdaptiveParamNoise, ParamNoiseConfig
from storage.db import open_database
from storage.models import Episode

#: Env seeds of the rollouts, away from any run's own.
FIRST_ENV_SEED = 10_000


def goal_share(
    env: object, agent: Agent, policy: torch.nn.Module | None, noise: AdaptiveParamNoise | None, episodes: int
) -> float:
    """Share of ``episodes`` with a return > 0; with ``noise``, a fresh perturbation each."""
    reached = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=FIRST_ENV_SEED + i)  # type: ignore[attr-defined]
        acting = agent.policy if policy is None else policy
        if noise is not None:
            noise.perturb(noise.perturbed_policy)
            acting = noise.perturbed_policy
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.act_with(acting, obs))  # type: ignore[attr-defined]
            total += float(reward)
            done = terminated or truncated
        reached += total > 0
    return reached / episodes


def sigma_at(session: object, run_id: int, step: int) -> float:
    """The sigma of the last training episode that started at or before ``step``."""
    state = session.scalars(  # type: ignore[attr-defined]
        select(Episode.explorer_state)
        .where(Episode.run_id == run_id, Episode.phase == "train", Episode.global_step <= step)
        .order_by(Episode.global_step.desc())
        .limit(1)
    ).first()
    return float(state["sigma"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("db")
    parser.add_argument("run_id", type=int)
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    with open_database(args.db, create=False, read_only=True) as db, db.session() as session:
        run, config, env, agent, checkpoints = stored_run(session, args.run_id)
        assert isinstance(config.explorer, ParamNoiseConfig), "a parameter-noise run"
        initial = copy.deepcopy(agent)  # the step-0 actor and normalizer
        print("step\tsigma\tgreedy\tperturbed\tperturbed initial actor")
        for checkpoint, _ in loaded_checkpoints(db, run, agent, checkpoints):
            sigma = sigma_at(session, run.id, checkpoint.step)
            shares = [goal_share(env, agent, None, None, args.episodes)]
            for actor in (agent, initial):
                noise = AdaptiveParamNoise(
                    actor, np.random.default_rng(0), config.explorer, torch.Generator().manual_seed(0)
                )
                noise.sigma = sigma
                shares.append(goal_share(env, actor, None, noise, args.episodes))
            print(f"{checkpoint.step}\t{sigma:.3f}\t" + "\t".join(f"{s:.2f}" for s in shares))


if __name__ == "__main__":
    main()
