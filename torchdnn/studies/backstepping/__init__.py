"""Adaptive backstepping of strict-feedback delay plants (Ge, Hong & Lee): the experiments
delay-openloop, delay-backstepping, delay-backstepping-order3 and delay-backstepping-sweep."""
