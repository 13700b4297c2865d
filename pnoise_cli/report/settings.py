"""What tells settings apart: the keys whose values differ between the stored configs of several
setting hashes, so that a reading which splits one (env, agent, explorer) into several settings
can say why (``protocol.episodes=5 | 2000``) instead of pooling them without a word.

A setting is a stored config without its seed (``run_config.setting_hash_of``); it is read as
the setting hash reads it (``run_config.hashed_form``: ``RESULT_NEUTRAL`` keys, and ``ADDED_LATER``
keys at the value earlier runs had, left out; ``REMOVED_LATER`` keys put back at the value earlier
runs had), so two configs this module calls equal always share one setting hash, and an old run
and a new one of one setting do not differ in a key that left the config.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from pnoise_cli.config.run_config import hashed_form
from storage.models import Run

#: Shown for a key that one setting's config has and another's lacks.
ABSENT = "(absent)"
#: Top-level keys of a stored config that are not a section of settings.
_NOT_SETTINGS = frozenset({"seed"})


def flat_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """A stored config (RunConfig.to_dict) as {"section.key": value}, without the seed and the
    keys the setting hash leaves out; nested dicts (env kwargs) flatten further ("env.kwargs.n")."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping) and value:
            for key, inner in value.items():
                walk(f"{prefix}.{key}" if prefix else str(key), inner)
        else:
            flat[prefix] = value

    for key, value in hashed_form(dict(config)).items():
        if key not in _NOT_SETTINGS:
            walk(key, value)
    return flat


def differing_settings(configs: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """For each setting hash, its values of the keys on which ``configs`` (hash -> one stored
    config of it) do not all agree; ABSENT where its config lacks a key another has. Empty dicts
    when there is one setting."""
    flats = {setting: flat_settings(config) for setting, config in configs.items()}
    keys = sorted({key for flat in flats.values() for key in flat})
    differing = [key for key in keys if len({_text(flat.get(key, ABSENT)) for flat in flats.values()}) > 1]
    return {setting: {key: flat.get(key, ABSENT) for key in differing} for setting, flat in flats.items()}


def _text(value: Any) -> str:
    """A setting's value as one comparable, printable string (JSON for lists and dicts)."""
    if value is ABSENT:
        return ABSENT
    if isinstance(value, str):
        return value
    return json.dumps(value, sort_keys=True)


def describe_setting(values: Mapping[str, Any]) -> str:
    """One setting's differing values: "protocol.episodes=5, agent.gamma=0.9"; "" for none."""
    return ", ".join(f"{key}={_text(value)}" for key, value in values.items())


def describe_split(settings: Sequence[Mapping[str, Any]]) -> str:
    """The differing keys of a split, each with its values across the settings, in the order
    given: "protocol.episodes=5 | 2000; agent.gamma=0.9 | 0.99"."""
    if not settings:
        return ""
    values_of = {key: " | ".join(_text(each.get(key, ABSENT)) for each in settings) for key in settings[0]}
    return "; ".join(f"{key}={values}" for key, values in values_of.items())


def configs_of(session: Session, setting_hashes: Sequence[str]) -> dict[str, dict[str, Any]]:
    """One stored config per setting hash (the lowest run id's): all runs of a setting share its
    settings, so any one of them says what they are."""
    found: dict[str, dict[str, Any]] = {}
    wanted = sorted(set(setting_hashes))
    # Chunks keep the IN list within every backend's limit on bound parameters.
    for start in range(0, len(wanted), 500):
        query = (
            select(Run.setting_hash, Run.config)
            .where(Run.setting_hash.in_(wanted[start : start + 500]))
            .order_by(Run.id)
        )
        for setting, config in session.execute(query):
            found.setdefault(setting, config)
    return found
