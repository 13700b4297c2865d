"""Sparse-reward continuous-control environments of thesis section 5.3.1.2.

The thesis takes them from Houthooft et al. (2016), VIME (github.com/openai/vime, ``envs/*_x.py``),
which builds them on rllab (github.com/rll/rllab). They are ported here onto gymnasium + MuJoCo
with the rules kept; the box2d models of rllab (cart-pole, double pendulum) and the gather arena
are rebuilt as MJCF files in ``assets/``. Registered ids (``envs/__init__.py``, T = 500):
``SparseMountainCar-v0``, ``SparseCartpoleSwingup-v0``, ``SparseDoublePendulum-v0``,
``SparseHalfCheetah-v1`` (rllab's 0.01 s step, the thesis' task; ``-v0``: gymnasium's 0.05 s),
``SparseSwimmerGather-v0``. Every env sets ``info["is_success"]`` on the
steps where its goal condition holds.
"""

from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).parent / "assets"

__all__ = ["ASSETS_DIR"]
