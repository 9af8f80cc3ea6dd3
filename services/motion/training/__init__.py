"""Staged training of the motion model (paper §III-B stages i-iii, plus iv)."""
