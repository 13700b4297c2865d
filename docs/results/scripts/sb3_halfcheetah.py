"""stable-baselines3's DDPG on HalfCheetah-v5 at pnoise's settings: the independent check of the
HalfCheetah finding that DDPG without noise beats Gaussian noise's plateau near 2000
(docs/results/continuous.md, "The stable-baselines3 cross-check, and the update schedule").

    python docs/results/scripts/sb3_halfcheetah.py --explore none|gaussian --seed S \
        --steps 300000 --out FILE.csv
    python docs/results/scripts/sb3_halfcheetah.py --summary FILE.csv [FILE.csv ...]

If SB3's DDPG without noise also leaves 2000 behind on this env while its Gaussian noise stalls
there, the cause is the env (gymnasium's HalfCheetah-v5 on MuJoCo 3) or a setting both share,
not pnoise's DDPG. The settings are pnoise's defaults for the dense tasks (thesis 5.3.2, Table
5.3), the ones the pnoise runs of those sections trained with: the networks of
``benchmarks/throughput_ddpg.py``'s ``sb3_ddpg_policy`` (64-64, LayerNorm, the action at the
critic's second layer, L2 1e-2 on the critic's hidden weights), both output layers from
U(-3e-3, 3e-3) (pnoise's ``agent.output_init``), observation normalization clipped to [-5, 5]
(``VecNormalize``), batch 128, tau 0.001, learning rates 1e-4 / 1e-3, one update per env step
from the first full batch on, Gaussian sigma 0.2, bootstrapping through the time limit.

Writes one CSV row per training episode (explorer, seed, episode, step, return: noise on, the
thesis' metric, 5.3.3), flushed as it goes, and at the end 5 noise-free evaluation episodes
(episode -1 .. -5, the observation normalized by the training statistics, frozen).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "benchmarks"))

import throughput_ddpg as bench  # noqa: E402  (the matched SB3 policy and the shared settings)

OUTPUT_INIT = 3e-3  # pnoise's DDPGConfig.output_init (Lillicrap et al.)
EVAL_EPISODES = 5


def uniform_output_layers(model: Any) -> None:
    """Actor and critic output layers from U(-OUTPUT_INIT, OUTPUT_INIT), copied to the targets."""
    from torch import nn

    actor_out = [m for m in model.actor.mu if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        for layer in (actor_out, model.critic.output):
            layer.weight.uniform_(-OUTPUT_INIT, OUTPUT_INIT)
            layer.bias.uniform_(-OUTPUT_INIT, OUTPUT_INIT)
    model.actor_target.load_state_dict(model.actor.state_dict())
    model.critic_target.load_state_dict(model.critic.state_dict())


def summary(files: list[Path]) -> None:
    """Per explorer and seed: training episodes, the median return of the last 100 (the thesis'
    metric) and of the final evaluation block; then the explorers' medians over seeds."""
    runs: dict[tuple[str, int], dict[str, list[float]]] = {}
    for path in files:
        with path.open() as f:
            for row in csv.DictReader(f):
                run = runs.setdefault((row["explorer"], int(row["seed"])), {"train": [], "eval": []})
                run["train" if int(row["episode"]) > 0 else "eval"].append(float(row["return"]))
    by_explorer: dict[str, list[tuple[float, float]]] = {}
    for (explorer, seed), run in sorted(runs.items()):
        last = float(np.median(run["train"][-100:]))
        final = float(np.median(run["eval"])) if run["eval"] else float("nan")
        by_explorer.setdefault(explorer, []).append((last, final))
        episodes = len(run["train"])
        print(f"{explorer} seed {seed}: {episodes} train episodes, last 100 {last:.0f}, eval {final:.0f}")
    for explorer, values in by_explorer.items():
        train, final = np.median([v[0] for v in values]), np.median([v[1] for v in values])
        print(f"{explorer}: {len(values)} seeds, train median {train:.0f}, eval median {final:.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--explore", choices=["none", "gaussian"])
    parser.add_argument("--seed", type=int)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--summary", type=Path, nargs="+", help="summarize these CSVs instead of training")
    args = parser.parse_args()
    if args.summary:
        summary(args.summary)
        return
    if args.explore is None or args.seed is None or args.out is None:
        parser.error("--explore, --seed and --out are needed to train")

    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    new_file = not args.out.exists()
    out = args.out.open("a", newline="")
    rows = csv.writer(out)
    if new_file:
        rows.writerow(["library", "explorer", "seed", "episode", "step", "return"])

    class EpisodeRows(BaseCallback):
        episodes = 0

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.episodes += 1
                    episode_return = info["episode"]["r"]
                    row = [self.episodes, self.num_timesteps, episode_return]
                    rows.writerow(["sb3", args.explore, args.seed, *row])
                    out.flush()
            return True

    env = VecNormalize(
        DummyVecEnv([lambda: Monitor(gym.make(bench.DDPG_ENV))]),
        norm_obs=True,
        norm_reward=False,
        clip_obs=bench.DDPG_OBS_CLIP,
        gamma=bench.DDPG_GAMMA,
    )
    act_dim = int(env.action_space.shape[0])
    sigma = bench.DDPG_SIGMA if args.explore == "gaussian" else 0.0
    model = bench.sb3_two_rate_ddpg()(
        bench.sb3_ddpg_policy(),
        env,
        learning_rate=bench.DDPG_CRITIC_LR,
        buffer_size=bench.DDPG_BUFFER_SIZE,
        learning_starts=bench.DDPG_BATCH_SIZE,
        batch_size=bench.DDPG_BATCH_SIZE,
        tau=bench.DDPG_TAU,
        gamma=bench.DDPG_GAMMA,
        train_freq=1,
        gradient_steps=1,
        action_noise=NormalActionNoise(np.zeros(act_dim), sigma * np.ones(act_dim)) if sigma else None,
        policy_kwargs=dict(net_arch=bench.DDPG_HIDDEN),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    uniform_output_layers(model)
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=EpisodeRows())
    seconds = time.perf_counter() - start

    env.training = False  # the evaluation reads the training statistics and leaves them as they are
    eval_env = gym.make(bench.DDPG_ENV)
    for episode in range(EVAL_EPISODES):
        obs, _ = eval_env.reset(seed=10_000 + args.seed * EVAL_EPISODES + episode)
        total, over = 0.0, False
        while not over:
            action, _ = model.predict(env.normalize_obs(obs), deterministic=True)
            obs, reward, terminated, truncated, _ = eval_env.step(action)
            total += float(reward)
            over = terminated or truncated
        rows.writerow(["sb3", args.explore, args.seed, -(episode + 1), args.steps, total])
    out.close()
    rate = args.steps / seconds
    print(f"{args.explore} seed {args.seed}: {args.steps} steps in {seconds:.0f} s ({rate:.0f}/s)")


if __name__ == "__main__":
    main()
