"""Neuro tracking and regulation of chaotic plants (book ch. 6-7) with the compensators and
the model-free baselines."""
