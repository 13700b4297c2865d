"""The registry: agents, explorers and env families, which combinations work, and how to build a
run from its config."""
