"""Gymnasium environments of pnoise, registered under gymnasium ids on import."""

from __future__ import annotations

import gymnasium as gym

if "Chain-v0" not in gym.registry:
    gym.register(id="Chain-v0", entry_point="envs.chain:ChainEnv")
