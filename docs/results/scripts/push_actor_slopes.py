"""How far a FetchPush run's actor moves the arm, and how steep its critic is in the action.

    python docs/results/scripts/push_actor_slopes.py DB RESUME_FILE [RESUME_FILE ...] [--states 4000]

For each resume checkpoint of run 1 of DB: on ``--states`` states of the run's own replay (own
goals, through its normalizer), the mean |pi(s)| per action component and the mean |dQ/da| of
its critic at a = pi(s). With HER's action penalty (action_l2 * mean(pi^2)) the actor settles
where the critic's slope balances the penalty's, so the two move together. Nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from push_exploration import from_resume_file, stored_run

from pnoise_cli.registry import make_env


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("db")
    parser.add_argument("resume_files", nargs="+")
    parser.add_argument("--states", type=int, default=4000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    _run, config = stored_run(args.db, 1)
    env = make_env(config)
    print("| step | sigma | mean \\|pi\\| (x, y, z) | mean \\|dQ/da\\| at pi (x, y, z) | mean Q |")
    print("|---:|---:|---|---|---:|")
    for path in args.resume_files:
        agent, sigma, step = from_resume_file(config, env, Path(path))
        states = agent.normalizer(agent.replay.sample_states(args.states))
        with torch.no_grad():
            pi = agent.actor.fast_forward(states)
        action = pi.clone().requires_grad_(True)
        q = agent.critic(states, action)
        (slope,) = torch.autograd.grad(q.sum(), action)
        sizes = ", ".join(f"{v:.3f}" for v in np.abs(pi.numpy()).mean(0)[:3])
        slopes = ", ".join(f"{v:.3f}" for v in slope.abs().mean(0).numpy()[:3])
        shown = "-" if sigma is None else f"{sigma:.3f}"
        print(f"| {step} | {shown} | {sizes} | {slopes} | {float(q.detach().mean()):.2f} |")
    env.close()


if __name__ == "__main__":
    main()
