"""How a config section says that one of its settings is out of range: one line, naming the
setting as ``--set`` writes it, so the CLI prints it and exits with code 2."""

from __future__ import annotations

from collections.abc import Mapping

from pnoise_cli.errors import UsageError


def check_settings(section: str, config: object, rules: Mapping[str, tuple[bool, str]]) -> None:
    """``rules``: setting name -> (whether its value is allowed, what is allowed). Raises a
    UsageError for the first setting that is not, e.g. ``--set explorer.temperature=0.0 is out
    of range: the Boltzmann temperature must be > 0``."""
    for name, (ok, allowed) in rules.items():
        if not ok:
            raise UsageError(f"--set {section}.{name}={getattr(config, name)!r} is out of range: {allowed}")
