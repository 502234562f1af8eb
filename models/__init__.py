"""Perception networks (CNN weight classifier, LSTM disturbance model), data generators, training."""
