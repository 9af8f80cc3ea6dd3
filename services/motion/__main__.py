"""``python -m services.motion``: Algorithm 1 + occupancy for every person on hrc/pose/*/pose3d."""
from services.motion.config import MotionSettings
from services.motion.service import run
from shared.service import run_service

if __name__ == "__main__":
    raise SystemExit(run_service("motion", MotionSettings, run))
