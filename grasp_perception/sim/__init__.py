"""Synthetic RGB-D bin scenes with ground truth: shapes, drop simulation, rendering, noise."""
