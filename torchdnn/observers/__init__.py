"""State observers: the DNN (Luenberger + delay term) observer, the high-gain observer and
the ozonation neuro-observer, as loop components."""
