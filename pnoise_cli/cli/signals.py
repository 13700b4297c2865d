"""Signals: SIGTERM ends a run the way Ctrl-C does."""

from __future__ import annotations

import signal
from typing import Any


def sigterm_as_interrupt() -> None:
    """Let `kill` end a run the way Ctrl-C does: marked interrupted, with what it wrote kept.

    Only the first signal interrupts: later SIGTERMs and SIGINTs (a sweep that signals its
    workers after the terminal's Ctrl-C already reached them) are ignored, so they cannot cut
    short the write that marks the run interrupted. Each call installs the handler afresh (a
    sweep worker calls it per cell)."""

    def handler(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, signal.default_int_handler)
