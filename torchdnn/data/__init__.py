"""Datasets from simulated plants: recipes, generation, trajectory windows."""
