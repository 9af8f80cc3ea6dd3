"""Test protocols (literature and deployment), metrics and baselines of the motion model."""
