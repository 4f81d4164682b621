"""DNN observers (book ch. 5-6): estimation on the modified Van der Pol oscillator against
the high-gain observer and the EKF, and observer-based tracking."""
