"""Synthetic indoor scenes with full ground truth (``gasmap synth OUT --seed N``)."""
