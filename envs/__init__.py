"""Gymnasium environments of pnoise, registered under gymnasium ids on import."""

from __future__ import annotations

import gymnasium as gym

if "Chain-v0" not in gym.registry:
    gym.register(id="Chain-v0", entry_point="envs.chain:ChainEnv")

# Sparse-reward continuous control of thesis 5.3.1.2 (rllab / VIME definitions), T = 500 steps.
SPARSE_ENVS = {
    "SparseMountainCar-v0": "envs.sparse.mountain_car:SparseMountainCarEnv",
    "SparseCartpoleSwingup-v0": "envs.sparse.cartpole_swingup:SparseCartpoleSwingupEnv",
    "SparseDoublePendulum-v0": "envs.sparse.double_pendulum:SparseDoublePendulumEnv",
    "SparseHalfCheetah-v0": "envs.sparse.half_cheetah:SparseHalfCheetahEnv",
    "SparseHalfCheetah-v1": "envs.sparse.half_cheetah:SparseHalfCheetahEnv",
    "SparseSwimmerGather-v0": "envs.sparse.swimmer_gather:SparseSwimmerGatherEnv",
}
#: Keyword arguments an id fixes. SparseHalfCheetah-v1 is the thesis' task: rllab's control step
#: of one MuJoCo step of 0.01 s (rllab's cheetah model sets no frame skip), so T = 500 is the 5 s
#: VIME's rule gives the cheetah to pass x = 5 m; v0 keeps gymnasium's 5 steps (25 s), as the
#: runs stored before v1 existed trained on it.
SPARSE_KWARGS = {"SparseHalfCheetah-v1": {"frame_skip": 1}}
for _env_id, _entry_point in SPARSE_ENVS.items():
    if _env_id not in gym.registry:
        gym.register(
            id=_env_id, entry_point=_entry_point, max_episode_steps=500, kwargs=SPARSE_KWARGS.get(_env_id, {})
        )

# Atari 2600 games of thesis 5.2.1 with the DQN preprocessing of Mnih et al. (2015), as
# "pnoise/<Game>-v0"; other ale-py games are registered when first named by their ALE id.
from envs.atari import THESIS_GAMES, register_atari  # noqa: E402

for _game, (_rom, _n_actions) in THESIS_GAMES.items():
    register_atari(_game, _rom)
