"""Gradient (off-line) training of identifiers: Lightning module, baselines, evaluation."""
