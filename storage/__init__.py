"""pnoise storage: the SQL database of runs (``db``, ``run_store``) and MCAP episode recordings
(``recording``). Import the submodules directly; this package file stays empty so that importing
one part does not pull in the others' dependencies."""
