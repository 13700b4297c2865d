"""Checkpoints: what a run saves to act again (``pnoise eval``) and its row in the database."""

from __future__ import annotations

from typing import Any

import torch

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import RunConfig
from storage.db import Database
from storage.run_store import RunStore


def save_checkpoint(
    db: Database,
    store: RunStore,
    agent: Agent,
    explorer: Any,
    config: RunConfig,
    step: int,
    episode: int,
) -> None:
    """``runs/<id>/checkpoint-<step>.pt``: the agent's and explorer's state, the counters and the
    config, registered with the run (with its sha256)."""
    folder = db.ensure_data_dir() / "runs" / str(store.run_id)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:09d}.pt"
    torch.save(
        {
            "agent": agent.state_dict(),
            "explorer": explorer.state_dict(),
            "global_step": step,
            "episode": episode,
            "config": config.to_dict(),
        },
        path,
    )
    store.add_checkpoint(step=step, episode=episode, path=path)
