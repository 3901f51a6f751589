"""Inference: monocular depth and odometry from trained checkpoints."""
