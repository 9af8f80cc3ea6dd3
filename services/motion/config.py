"""Motion *service* settings (MotionSettings, env HRC_MOTION_*) live here.

NOTE for developers: the learned model's architecture config moved to
services/motion/model_config.py (MotionModelConfig); this file is the service's runtime config.
"""
from services.motion.model_config import MotionModelConfig  # noqa: F401  (transitional re-export)
