"""One logging set-up for all services (no prints in service code)."""
from __future__ import annotations

import logging
import os
import sys

FORMAT = "%(asctime)s.%(msecs)03d %(levelname)-5s %(name)s: %(message)s"


def setup_logging(service: str, level: str | None = None) -> logging.Logger:
    """Configure the root logger once (level from HRC_LOG_LEVEL) and return the service's logger."""
    level = (level or os.environ.get("HRC_LOG_LEVEL", "INFO")).upper()
    root = logging.getLogger()
    if not getattr(root, "_hrc_configured", False):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(FORMAT, datefmt="%H:%M:%S"))
        root.handlers[:] = [handler]
        root._hrc_configured = True  # type: ignore[attr-defined]
    root.setLevel(level)
    return logging.getLogger(service)
