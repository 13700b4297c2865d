"""pnoise's results in a notebook: each function reads a database (a URL or an SQLite file) or a
bundle folder (`pnoise export`) and returns a pandas DataFrame. docs/api.md lists the columns.

    import pnoise
    train = pnoise.episodes("pnoise.db")              # training episodes (phase="eval" or "all")
    table = pnoise.compare("bundle/", by="agent,explorer")

Needs the export extra: pip install 'pnoise[export]'.
"""

from pnoise_cli.api import compare, episodes, evaluations, metrics, runs

__all__ = ["compare", "episodes", "evaluations", "metrics", "runs"]
