"""Run configurations: the config dataclasses, ``--set`` overrides, and how a sweep applies them."""
