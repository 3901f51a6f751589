"""Training: the loop, checkpoints, distributed set-up and validation."""
