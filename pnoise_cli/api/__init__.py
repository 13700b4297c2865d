"""The Python API behind ``import pnoise``: a database's or a bundle's results as pandas
DataFrames (``frames``: runs, episodes, evaluations, metrics; ``comparison``: compare's table).
docs/api.md documents the columns."""

from pnoise_cli.api.comparison import compare
from pnoise_cli.api.frames import episodes, evaluations, metrics, runs

__all__ = ["compare", "episodes", "evaluations", "metrics", "runs"]
