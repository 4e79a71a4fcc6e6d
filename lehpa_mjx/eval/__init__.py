"""Evaluation of a controller against passive mode (paper section IV, Eq. (6)-(10))."""
