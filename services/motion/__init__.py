"""motion service."""
