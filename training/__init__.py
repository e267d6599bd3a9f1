"""Data, simulator, losses, checkpoints and the train/evaluate/benchmark CLIs."""
