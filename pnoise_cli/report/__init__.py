"""Read-only views of a pnoise database: ``compare`` tables across runs and the database summary."""
