"""The closed loop: batches, the two drivers, trajectory columns and results."""
