"""Whether a DDPG run's critic still tells the actor anything (issue #11 item 7), at each stored
policy checkpoint: the largest hidden weight of the critic's state layer and of its joint layer
(where the action comes in), the share of the joint layer's ReLUs that are active, and the
largest |dQ/da| over a grid of the observation box (through the stored normalizer) at the
actor's own actions; and how far the actor's parameters moved since the previous checkpoint
(0: bit for bit the same actor).

    python docs/results/scripts/critic_health.py DB RUN_ID [--grid 30]
"""

from __future__ import annotations

import argparse

import torch
from actor_saturation import grid_of, loaded_checkpoints, stored_run  # this folder's script

from storage.db import open_database


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("db")
    parser.add_argument("run_id", type=int)
    parser.add_argument("--grid", type=int, default=30)
    args = parser.parse_args()
    with open_database(args.db, create=False, read_only=True) as db, db.session() as session:
        run, _, env, agent, checkpoints = stored_run(session, args.run_id)
        critic = agent.critic  # type: ignore[attr-defined]
        previous: dict[str, torch.Tensor] | None = None
        print("step\tmax|W| state layer\tmax|W| joint layer\tjoint ReLUs active\tmax|dQ/da|\tactor moved by")
        for checkpoint, state in loaded_checkpoints(db, run, agent, checkpoints):
            states = agent.normalizer(grid_of(env.observation_space, args.grid))  # type: ignore[attr-defined]
            actions = agent.actor(states).detach().requires_grad_(True)  # type: ignore[attr-defined]
            critic(states, actions).sum().backward()
            with torch.no_grad():
                joint = critic.joint_layers(torch.cat([critic.state_layers(states), actions], -1))
                weights = [float(critic.state_layers[0].weight.abs().max())]
                weights.append(float(critic.joint_layers[0].weight.abs().max()))
            actor = {k: v.clone() for k, v in state["agent"]["actor"].items()}
            moved = (
                "-"
                if previous is None
                else f"{max(float((actor[k] - previous[k]).abs().max()) for k in actor):.2g}"
            )
            previous = actor
            gradient = float(actions.grad.abs().max())  # type: ignore[union-attr]
            active = float((joint > 0).float().mean())
            print(
                f"{checkpoint.step}\t{weights[0]:.2g}\t{weights[1]:.2g}\t{active:.3f}\t{gradient:.2g}\t{moved}"
            )


if __name__ == "__main__":
    main()
