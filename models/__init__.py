"""The paper's networks: CNN weight classifier and disturbance LSTM (inference and checkpoints).

``models.cnn``, ``models.lstm`` and ``models.checkpoint`` are what the companion loads on the board;
``models.training`` (renderer, datasets, trainers) sits above the lab and is never imported by them.
"""
