"""Synthetic scenes with known ground truth, baselines and evaluation."""
