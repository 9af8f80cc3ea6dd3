"""python -m services.pose2d: the pose2d service (simulated detector + stereo triangulation)."""
from services.pose2d.config import Pose2DSettings
from services.pose2d.service import run
from shared.service import run_service

if __name__ == "__main__":
    raise SystemExit(run_service("pose2d", Pose2DSettings, run))
