"""Training side of the networks: box-photo renderer, datasets, trainers (may use the lab)."""
