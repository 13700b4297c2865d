#!/usr/bin/env bash
# Short runs that cover every training path (chain, Bootstrapped DQN, Boltzmann, eps-greedy, a
# sparse and a dense MuJoCo task with each continuous explorer, FetchReach with 16 envs, Atari).
# Run it with two versions of the code into two databases and compare them with
# same_episodes.py: a refactor that keeps results gives identical episodes.
#   bash docs/results/scripts/reference_runs.sh OUT.db
set -euo pipefail
db=${1:?usage: reference_runs.sh OUT.db}
train() { python -m pnoise_cli train --db "$db" --quiet "$@" >/dev/null; }
export MUJOCO_GL=${MUJOCO_GL:-osmesa}

for explore in param eps-greedy boltzmann none; do
    train --agent dqn --explore "$explore" --env Chain-v0 --env-kwarg n=10 --seed 0 --episodes 120
done
train --agent bootstrapped-dqn --explore none --env Chain-v0 --env-kwarg n=10 --seed 1 --episodes 60
train --agent dqn --explore param --env Chain-v0 --env-kwarg n=20 --seed 2 --episodes 80 --set checkpoint_every_episodes=40
# Step-scheduled evaluation blocks; budgets that end mid-episode are left out on purpose (see CONTRIBUTING.md).
short="--set eval_every_steps=1000 --set eval_episodes=2"
for explore in param gaussian ou none; do
    # shellcheck disable=SC2086
    train --agent ddpg --explore "$explore" --env SparseMountainCar-v0 --seed 0 --steps 3000 $short
done
# shellcheck disable=SC2086
train --agent ddpg --explore param --env HalfCheetah-v5 --seed 0 --steps 3000 $short
for agent in her ddpg; do
    for explore in param eps-gaussian; do
        train --agent "$agent" --explore "$explore" --env FetchReach-v4 --seed 0 --steps 4000 \
            --set eval_every_steps=1000 --set eval_episodes=3
    done
done
train --agent dqn-policy-head --explore param-eps --env Pong --seed 0 --steps 600 \
    --set learning_starts_steps=200 --set buffer_size=2000 --set eval_every_steps=300 --set eval_episodes=1 \
    --set target_update_interval=100
train --agent dqn --explore eps-greedy --env Breakout --env-kwarg fire=1 --seed 0 --steps 500 \
    --set learning_starts_steps=200 --set buffer_size=2000 --set anneal_length=400
