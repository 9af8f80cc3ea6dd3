"""pose2d service."""
