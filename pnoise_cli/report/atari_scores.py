"""Random and human scores of the thesis' 21 Atari games, for human-normalized scores
(R - random) / (human - random).

Source: the per-game random-agent and professional-human-tester scores of Mnih et al. (2015),
Nature 518, "Human-level control through deep reinforcement learning", Extended Data Table 2
(30 no-op starts, 5 minutes of emulator time for humans), as transcribed for all 57 games in
DeepMind's dqn_zoo (`dqn_zoo/atari_data.py`) and in Badia et al. (2020, Agent57), which use the
same numbers. These are published measurements, not ours.
"""

from __future__ import annotations

SOURCE = "Mnih et al. (2015), Extended Data Table 2: random and human scores, 30 no-op starts"

# game: (random, human)
ATARI_RANDOM_HUMAN: dict[str, tuple[float, float]] = {
    "Alien": (227.8, 7127.7),
    "Amidar": (5.8, 1719.5),
    "BankHeist": (14.2, 753.1),
    "BeamRider": (363.9, 16926.5),
    "Breakout": (1.7, 30.5),
    "Enduro": (0.0, 860.5),
    "Freeway": (0.0, 29.6),
    "Frostbite": (65.2, 4334.7),
    "Gravitar": (173.0, 3351.4),
    "MontezumaRevenge": (0.0, 4753.3),
    "Pitfall": (-229.4, 6463.7),
    "Pong": (-20.7, 14.6),
    "PrivateEye": (24.9, 69571.3),
    "Qbert": (163.9, 13455.0),
    "Seaquest": (68.4, 42054.7),
    "Solaris": (1236.3, 12326.7),
    "SpaceInvaders": (148.0, 1668.7),
    "Tutankham": (11.4, 167.6),
    "Venture": (0.0, 1187.5),
    "WizardOfWor": (563.5, 4756.5),
    "Zaxxon": (32.5, 9173.3),
}


def game_name(env_id: str) -> str:
    """'Pong', 'ALE/Pong-v5' or 'pnoise/Pong-v0' -> 'Pong'."""
    return env_id.split("/")[-1].split("-v")[0]


def human_normalized(env_id: str, score: float) -> float | None:
    """(score - random) / (human - random), or None for a game without published scores here."""
    scores = ATARI_RANDOM_HUMAN.get(game_name(env_id))
    if scores is None:
        return None
    random, human = scores
    return (score - random) / (human - random)
