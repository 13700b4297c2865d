"""Evaluation: solve rules, the success metric, and ``pnoise eval``."""
