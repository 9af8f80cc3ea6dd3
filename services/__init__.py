"""The four pipeline services: camera -> pose2d -> motion -> shield."""
