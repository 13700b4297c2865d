"""Training: the loop, its recordings, progress display, provenance and seeding."""
