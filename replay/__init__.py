"""Replay of logged passes: back into Rerun, and raw sensor logs back through the estimator."""
