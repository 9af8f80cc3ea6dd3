"""shield service."""
