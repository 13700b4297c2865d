"""The registry: agents, explorers and env families, which combinations work, and how to build a
run from its config. Import from here; the modules inside are its parts."""

from pnoise_cli.registry.tables import (
    AGENTS,
    ENVS,
    EXPLORERS,
    Seeds,
    apply_device,
    build_agent,
    build_explorer,
    combination_problem,
    config_from_dict,
    default_config,
    env_key,
    explorer_config,
    finish_config,
    make_env,
    records_frames,
    resolve_config,
    solve_rule,
)

__all__ = [
    "AGENTS",
    "ENVS",
    "EXPLORERS",
    "Seeds",
    "apply_device",
    "build_agent",
    "build_explorer",
    "combination_problem",
    "config_from_dict",
    "default_config",
    "env_key",
    "explorer_config",
    "finish_config",
    "make_env",
    "records_frames",
    "resolve_config",
    "solve_rule",
]
