"""Does SparseCartpoleSwingup pay untrained behaviours? Episodes of the env (T = 500, its own
reset distribution) under policies that learn nothing, in the normalized action units the
agents use (1 = 10 N): the zero action (an untrained DDPG actor outputs about 0, its output layer
drawn from U(-3e-3, 3e-3)), that zero plus each action noise of the sparse runs (Gaussian
sigma 0.6; OU sigma 0.6, theta 0.15, dt 1e-2), and a constant full push (a saturated actor).

    python docs/results/scripts/swingup_untrained.py [--episodes 1000] [--seed 0]

Prints per policy: episodes with a reward, rewarded steps, and the median episode length (an
episode ends when the cart leaves |x| <= 3).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the sparse envs)

FORCE = 10.0  # the env's action bound: a normalized action a is a force of 10 a newtons
Policy = Callable[[np.random.Generator], Callable[[], float]]


def zero(rng: np.random.Generator) -> Callable[[], float]:
    return lambda: 0.0


def gaussian(rng: np.random.Generator) -> Callable[[], float]:
    return lambda: float(np.clip(rng.normal(0.0, 0.6), -1, 1))


def ou(rng: np.random.Generator) -> Callable[[], float]:
    x = [0.0]

    def step() -> float:
        x[0] += 0.15 * (0.0 - x[0]) * 1e-2 + 0.6 * np.sqrt(1e-2) * rng.normal()
        return float(np.clip(x[0], -1, 1))

    return step


def push(direction: float) -> Policy:
    return lambda rng: lambda: direction


POLICIES: dict[str, Policy] = {
    "zero": zero,
    "zero + Gaussian 0.6": gaussian,
    "zero + OU 0.6": ou,
    "full push right": push(1.0),
    "full push left": push(-1.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = gym.make("SparseCartpoleSwingup-v0")
    print("policy\tepisodes with a reward\trewarded steps\tmedian episode length")
    for index, (name, make) in enumerate(POLICIES.items()):
        rng = np.random.default_rng([args.seed, index])
        rewarded_episodes, rewarded_steps, lengths = 0, 0, []
        for episode in range(args.episodes):
            env.reset(seed=args.seed * 1_000_000 + index * 100_000 + episode)
            act = make(rng)  # a fresh process per episode, as the explorers reset theirs
            total, length, done = 0.0, 0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(np.array([FORCE * act()]))
                total += float(reward)
                length += 1
                done = terminated or truncated
            rewarded_episodes += total > 0
            rewarded_steps += int(total)
            lengths.append(length)
        print(
            f"{name}\t{rewarded_episodes}/{args.episodes}\t{rewarded_steps}\t{int(np.median(lengths))}",
            flush=True,
        )


if __name__ == "__main__":
    main()
