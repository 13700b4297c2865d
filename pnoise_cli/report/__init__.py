"""Read-only views of a pnoise database: ``compare`` tables across runs (``compare``), scores
aggregated across envs (``aggregate``), the HTML report with its figures (``html``, ``figures``,
``curves``), regression checks against a saved baseline (``baseline``) and the database summary
(``summary``)."""
