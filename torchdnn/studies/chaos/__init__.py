"""Identification of chaotic systems (Lorenz, Duffing, Chua) by a DNN with the Riccati law."""
