"""Run configuration: the run's config, its protocol and env sections, and ``--set`` overrides.

A run's config has four sections (agent, explorer, protocol, env) plus the seed. The agent
section is one of the dataclasses of :mod:`pnoise_cli.config.agents`; the explorer section is
the config dataclass of the explorer's own module (``pnoise_cli.explorers.*``). Defaults depend
on the env family (thesis 5.1.1 for the chain); `--set section.key=value` (or a bare `key=value`
when the key names one field in one section) overrides any of them. The resolved config is
stored with the run, so a stored run says exactly what it ran with.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pnoise_cli.config.checks import (
    MAX_EPISODES,
    MAX_EVAL_EPISODES,
    MAX_STEPS,
    check_count,
    check_settings,
)
from pnoise_cli.config.settings import field_types, setting
from pnoise_cli.errors import UsageError


@dataclass
class ProtocolConfig:
    """How training and evaluation alternate, and when a run counts as solved (thesis 5.1.1)."""

    episodes: int | None = setting(
        2000, "cap on training episodes (null: no cap; --episodes)", low=1, high=MAX_EPISODES
    )
    steps: int | None = setting(
        None, "cap on training env steps (null: no cap; --steps)", low=1, high=MAX_STEPS
    )
    # After each training episode: one noise-free evaluation rollout (thesis 5.1.1).
    eval_every_episodes: int = setting(1, "training episodes between evaluations (0: by steps)", low=0)
    # Continuous control evaluates by env steps.
    eval_every_steps: int = setting(0, "env steps between evaluation blocks (0: by episodes)", low=0)
    eval_episodes: int = setting(1, "noise-free episodes per evaluation block", low=0, high=MAX_EVAL_EPISODES)
    solve_window: int = setting(
        100, "chain: solved after this many consecutive optimal evaluation returns", low=1
    )
    stop_when_solved: bool = setting(True, "end the run once it is solved")
    checkpoint_every_episodes: int = setting(
        0, "training episodes between policy checkpoints (0: only the final one)", low=0
    )
    # Not in the config hash (RESULT_NEUTRAL): a resumed run stores what the uninterrupted one would.
    checkpoint_every_steps: int = setting(
        100_000, "env steps between resume checkpoints (0: only when stopped)", low=0
    )
    # Not in the config hash either: a run shorter than checkpoint_every_steps (100 000 steps at
    # scale 0.1) would otherwise lose all its work to a crash.
    checkpoint_every_minutes: float = setting(
        10.0, "minutes of training between resume checkpoints, whatever the steps (0: by steps only)", low=0
    )
    metrics_every_steps: int = setting(1000, "env steps between stored losses and steps/s", low=1)
    # 1 is fastest for small networks and keeps runs reproducible.
    threads: int = setting(1, "torch CPU threads", low=1)

    def check(self) -> None:
        """A budget, and counts that can be met; the message names the option a user sets."""
        if self.episodes is not None:
            check_count("--episodes", self.episodes, MAX_EPISODES)
        if self.steps is not None:
            check_count("--steps", self.steps, MAX_STEPS)
        if self.episodes is None and self.steps is None:
            raise UsageError(
                "a run needs a budget: --episodes or --steps (protocol.episodes and protocol.steps are null)"
            )
        check_settings(
            "protocol",
            self,
            {
                "eval_episodes": (
                    0 <= self.eval_episodes <= MAX_EVAL_EPISODES,
                    f"it must be >= 0 and <= {MAX_EVAL_EPISODES}",
                ),
                "eval_every_episodes": (self.eval_every_episodes >= 0, "it must be >= 0"),
                "eval_every_steps": (self.eval_every_steps >= 0, "it must be >= 0"),
                "solve_window": (self.solve_window >= 1, "it must be >= 1"),
                "threads": (self.threads >= 1, "it must be >= 1"),
                "checkpoint_every_episodes": (
                    self.checkpoint_every_episodes >= 0,
                    "it must be >= 0 (0: only the final checkpoint)",
                ),
                "metrics_every_steps": (self.metrics_every_steps >= 1, "it must be >= 1"),
                "checkpoint_every_steps": (
                    self.checkpoint_every_steps >= 0,
                    "it must be >= 0 (0: resume checkpoints only when the run is stopped)",
                ),
                "checkpoint_every_minutes": (
                    math.isfinite(self.checkpoint_every_minutes) and self.checkpoint_every_minutes >= 0,
                    "it must be >= 0 (0: resume checkpoints by steps only)",
                ),
            },
        )


@dataclass
class EnvConfig:
    id: str
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunConfig:
    agent_name: str
    explorer_name: str
    env: EnvConfig
    seed: int
    agent: Any
    explorer: Any
    protocol: ProtocolConfig

    def to_dict(self) -> dict[str, Any]:
        return {
            "agent_name": self.agent_name,
            "explorer_name": self.explorer_name,
            "env": dataclasses.asdict(self.env),
            "seed": self.seed,
            "agent": dataclasses.asdict(self.agent),
            "explorer": dataclasses.asdict(self.explorer),
            "protocol": dataclasses.asdict(self.protocol),
        }

    def config_hash(self) -> str:
        """sha256 of the canonical JSON of the resolved config (``hash_config``): equal configs,
        equal hashes; the seed included, so one hash names one run's cell and seed."""
        return hash_config(self.to_dict())

    def setting_hash(self) -> str:
        """The config hash with the seed left out (``setting_hash_of``): runs that differ only in
        their seed share it, so a comparison groups a setting's seeds by it."""
        return setting_hash_of(self.to_dict())


def hash_config(config: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a stored config (RunConfig.to_dict), taken over its
    ``hashed_form``."""
    canonical = json.dumps(hashed_form(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def hashed_form(config: dict[str, Any]) -> dict[str, Any]:
    """A copy of a stored config as the config hash sees it. Settings that cannot change what a
    run stores (``RESULT_NEUTRAL``) are left out, and so are settings added later at the value
    that does what earlier runs did (``ADDED_LATER``); settings an agent's config lost after
    runs were stored (``REMOVED_LATER``) are put back at the value those runs had. So the
    hashes of runs made before either change stay as they were, and a sweep still skips them."""
    config = copy.deepcopy(config)
    for section, key in RESULT_NEUTRAL:
        config.get(section, {}).pop(key, None)
    for (section, key), earlier in ADDED_LATER.items():
        if section in config and config[section].get(key, earlier) == earlier:
            config[section].pop(key, None)
    for (section, key), earlier in removed_later(config).items():
        if isinstance(config.get(section), dict):
            config[section].setdefault(key, earlier)
    return config


def removed_later(config: dict[str, Any]) -> dict[tuple[str, str], object]:
    """The ``REMOVED_LATER`` settings of a stored config's agent and env: (section, key) -> the
    value the runs stored before the key left the config had."""
    agent, env_id = config.get("agent_name"), config.get("env", {}).get("id")
    return {
        (section, key): value
        for (a, e, section, key), value in REMOVED_LATER.items()
        if (a, e) == (agent, env_id)
    }


def hash_as_stored(config: RunConfig, stored: dict[str, Any]) -> str:
    """The config hash of ``config`` rebuilt from the stored config ``stored``, with the
    ``REMOVED_LATER`` settings ``stored`` holds at its values: the hash that run was stored with
    whenever ``config`` is what it ran with. A removed setting was never read by that agent, so
    whatever value it had, the run goes on as it ran (`pnoise resume`)."""
    rebuilt = config.to_dict()
    for section, key in removed_later(rebuilt):
        if key in stored.get(section, {}):
            rebuilt[section][key] = stored[section][key]
    return hash_config(rebuilt)


def setting_hash_of(config: dict[str, Any]) -> str:
    """``hash_config`` of a stored config without its seed: the hash of a setting, one per
    (agent, explorer, env with kwargs, every result-changing setting). The stored config is the
    source, so a migration backfills it from each row (storage/migrations, 0007)."""
    return hash_config({key: value for key, value in config.items() if key != "seed"})


SECTIONS = ("agent", "explorer", "protocol")
#: (section, key) of settings left out of the config hash: where a run checkpoints to resume
#: changes nothing it stores (a resumed run stores what the uninterrupted one would).
RESULT_NEUTRAL = (("protocol", "checkpoint_every_steps"), ("protocol", "checkpoint_every_minutes"))
#: (section, key) -> value of settings added after runs were stored, with the value that does
#: what those runs did: left out of the hash at that value, so the earlier runs keep their
#: hashes (a sweep skips them, `pnoise resume` accepts them) and only a run that sets another
#: value hashes differently.
ADDED_LATER: dict[tuple[str, str], object] = {
    ("explorer", "calibrate"): False,
    ("agent", "actor_waits_for_reward"): False,
}
#: (agent, env id, section, key) -> value of settings an agent's config held, unread, until runs
#: were stored with them, and the value those runs stored (the default then): a config of that
#: agent on that env that lacks the key is hashed with it at that value, so the earlier runs
#: keep their config and setting hashes. Plain DQN's config held Bootstrapped DQN's settings,
#: and the chain's DQN configs Atari's life loss, which no chain episode has; DQN on Atari
#: (AtariDQNConfig) never held the head settings, hence the env id. A stored run that set one to
#: another value keeps the hash it has, which no new run shares (docs/storage.md, "Configs stored
#: before issue 28").
REMOVED_LATER: dict[tuple[str, str, str, str], object] = {
    ("dqn", "Chain-v0", "agent", "heads"): 20,
    ("dqn", "Chain-v0", "agent", "mask_probability"): 0.5,
    ("dqn", "Chain-v0", "agent", "shared_layers"): 1,
    ("dqn", "Chain-v0", "agent", "terminal_on_life_loss"): False,
    ("bootstrapped-dqn", "Chain-v0", "agent", "terminal_on_life_loss"): False,
}

#: Other names ``--set`` accepts for a setting: the parallel-env settings of the goal-based agents
#: live in their agent section (they size the agent's rollout), but read naturally as ``envs.*``.
SETTING_ALIASES = {"envs.num": "agent.num_envs", "envs.mode": "agent.vector_env"}


def parse_literal(text: str) -> Any:
    """Parse a command-line value: JSON where it parses (numbers, true/false, null, lists),
    Python-style True/False/None, else the plain string."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_assignments(items: list[str], what: str) -> dict[str, Any]:
    """Parse ``key=value`` strings; a malformed one, or a key given twice (which value was
    meant?), is a UsageError naming the option."""
    parsed: dict[str, Any] = {}
    given: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise UsageError(f"malformed {what} {item!r}: expected key=value, e.g. {what} n=20")
        if key in given:
            raise UsageError(f"{what} {key} is given twice ({given[key]!r} and {item!r}); give it once")
        given[key] = item
        parsed[key] = parse_literal(value)
    return parsed


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Convert a parsed value to the field's declared type, or raise a UsageError."""
    hint = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if hint in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise UsageError(f"--set {key}: expected true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise UsageError(f"--set {key}: expected an integer, got {value!r}")
        return int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise UsageError(f"--set {key}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        return str(value)
    if hint is list:
        items = value if isinstance(value, list) else [parse_literal(v) for v in str(value).split(",")]
        return [_coerce(v, args[0], key) for v in items]
    return value


def _field_types(obj: Any) -> Mapping[str, Any]:
    return field_types(type(obj))


def coerce_setting(config: RunConfig, section: str, name: str, value: Any, key: str) -> Any:
    """``value`` converted to the type of setting ``section.name`` of ``config`` (a UsageError
    naming ``key`` where it cannot be), as ``--set`` converts it."""
    return _coerce(value, _field_types(getattr(config, section))[name], key)


def settings_of(config: RunConfig) -> list[str]:
    """Every ``section.key`` this run's config has, sorted: what ``--set`` may name."""
    return sorted(f"{name}.{f}" for name in SECTIONS for f in _field_types(getattr(config, name)))


def setting_section(config: RunConfig, key: str) -> str | None:
    """The section of this run's config that ``--set key`` names, or None when it has no such
    setting. ``section.key`` names its section; a bare key must be in exactly one. An unknown
    section or an ambiguous bare key is a UsageError: no other config would make them right."""
    key = SETTING_ALIASES.get(key, key)
    if "." in key:
        section_name, _, field_name = key.partition(".")
        if section_name not in SECTIONS:
            raise UsageError(
                f"--set {key}: unknown section {section_name!r}; use one of {', '.join(SECTIONS)}"
            )
        return section_name if field_name in _field_types(getattr(config, section_name)) else None
    owners = [name for name in SECTIONS if key in _field_types(getattr(config, name))]
    if len(owners) > 1:
        raise UsageError(f"--set {key} is ambiguous: write one of {', '.join(f'{o}.{key}' for o in owners)}")
    return owners[0] if owners else None


def apply_overrides(config: RunConfig, overrides: dict[str, Any]) -> set[str]:
    """Apply ``--set`` overrides in place and return the settings they set (``section.key``).
    ``section.key`` or a bare key that is unambiguous; a key this config does not have is a
    UsageError listing the ones it has, and so is one setting named twice (``gamma`` and
    ``agent.gamma``, or a setting and its alias)."""
    named: dict[str, str] = {}
    for given, value in overrides.items():
        key = SETTING_ALIASES.get(given, given)
        section_name = setting_section(config, key)
        if section_name is None:
            raise UsageError(
                f"--set {given}: no such setting for this run; settings are: {', '.join(settings_of(config))}"
                f"{suggestion(given, settings_of(config))}; {config_pointer(config)}"
            )
        target = getattr(config, section_name)
        field_name = key.partition(".")[2] if "." in key else key
        setting = f"{section_name}.{field_name}"
        if setting in named:
            raise UsageError(f"--set {named[setting]} and --set {given} both set {setting}; give it once")
        named[setting] = given
        setattr(target, field_name, _coerce(value, _field_types(target)[field_name], given))
    return set(named)


def close_settings(given: str, settings: list[str]) -> list[str]:
    """The ``section.key`` names in ``settings`` closest to ``given`` (difflib), by the whole
    name or by the key alone: "gama" and "agent.gama" -> ["agent.gamma"]."""
    full = difflib.get_close_matches(given, settings, n=3, cutoff=0.75)
    keys = difflib.get_close_matches(given.rpartition(".")[2], [s.partition(".")[2] for s in settings], n=3)
    return list(dict.fromkeys(full + [s for s in settings if s.partition(".")[2] in keys]))[:3]


def suggestion(given: str, settings: list[str]) -> str:
    """ "; did you mean agent.gamma?" for a close name, else nothing."""
    close = close_settings(given, settings)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def config_pointer(config: RunConfig) -> str:
    """Where a user reads every setting of this run with its meaning and range."""
    return (
        f"`pnoise config --agent {config.agent_name} --explore {config.explorer_name} --env"
        f" {config.env.id}` describes each"
    )
