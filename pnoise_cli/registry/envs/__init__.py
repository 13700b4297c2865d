"""The env table: every env a run can name, by family (one module per family), and the
families themselves.

Order matters only for display (``pnoise list``, "choose one of" in errors): the chain, dense
MuJoCo, sparse, the Atari games, Fetch.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import envs  # noqa: F401  (registers the pnoise gymnasium ids)
from pnoise_cli.registry.envs import atari, chain, fetch, mujoco
from pnoise_cli.registry.specs import EnvEntry, EnvFamily

__all__ = ["ENVS", "FAMILIES", "EnvTable"]


class EnvTable(dict[str, EnvEntry]):
    """The env registry: the listed envs, plus those ``fallback`` makes on first use from an id
    (any ale-py game named by its ALE id), which are not listed."""

    def __init__(self, entries: Iterable[EnvEntry], fallback: Callable[[str], EnvEntry | None]) -> None:
        super().__init__((entry.id, entry) for entry in entries)
        self.fallback = fallback

    def __missing__(self, env_id: str) -> EnvEntry:
        entry = self.fallback(env_id)
        if entry is None:
            raise KeyError(env_id)
        return entry

    def get(self, env_id: str, default: EnvEntry | None = None) -> EnvEntry | None:  # type: ignore[override]
        return dict.get(self, env_id) or self.fallback(env_id) or default

    def __contains__(self, env_id: object) -> bool:
        return dict.__contains__(self, env_id) or (
            isinstance(env_id, str) and self.fallback(env_id) is not None
        )


FAMILIES: dict[str, EnvFamily] = {
    family.name: family for family in (chain.FAMILY, mujoco.DENSE, mujoco.SPARSE, atari.FAMILY, fetch.FAMILY)
}

ENVS: EnvTable = EnvTable(
    [*chain.ENTRIES, *mujoco.DENSE_ENTRIES, *mujoco.SPARSE_ENTRIES, *atari.ENTRIES, *fetch.ENTRIES],
    fallback=atari.ale_env_entry,
)
