"""Sweeps: many lockstep runs of `holocart run` over a grid or a sample of parameters."""
