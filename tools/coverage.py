"""Camera coverage of the cell floor: where a standing person is seen by both cameras, by one, by none.

    python -m tools.coverage [--calibration stereo.yaml] [--robot-base 'x y z roll pitch yaw'] \\
        [--radius 2.0] [--out out/coverage.png]

Why: the pipeline triangulates only where both cameras see a person. Where one camera sees them the
single-view guard stops the robot for them (docs/pose2d.md); where none does, nobody is known, and the
shield's empty-cell CONTINUE holds only if nobody can reach the robot unseen. So the cameras must see,
with both views, everywhere a person can stand within the protective separation distance of the robot,
and at least one view must cover every way in beyond it. This tool says how far from the robot base
both views reach (``two_view_radius_m``: every floor point closer than this is seen by both) and draws the
map, for a calibration file (the format ``HRC_CAMERA_CALIBRATION_FILE`` reads) or, without one, the
SIMULATED rig of ``make run``.

A floor point counts as seen by a camera when at least :data:`MIN_RAY_JOINTS` joints of a standing person
(the simulator's 1.75 m body, its pelvis above the point) fall inside the image in front of the lens: what
pose2d needs for a viewing ray. Occluders (the robot, tables) are not modelled, so the map is an upper
bound on what the cameras see.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from services.camera.calibration_file import CalibrationFileError, load_calibration
from services.camera.config import CameraSettings
from services.camera.rig import PinholeCamera, placed, sim_rig
from services.camera.simulation.scenario import HumanScript, Scenario, stand
from services.camera.simulation.scripted import ScriptedMotion
from services.pose2d.single_view import MIN_RAY_JOINTS
from shared.base_pose import IDENTITY_SPEC, BasePose, parse_base_pose
from shared.joints import JOINT_INDEX

log = logging.getLogger("tools.coverage")
HIPS = [JOINT_INDEX["l_hip"], JOINT_INDEX["r_hip"]]


def sim_cameras(base: BasePose | None = None) -> list[PinholeCamera]:
    """The SIMULATED cameras of ``make run`` (CameraSettings defaults), placed with the cell at ``base``."""
    s = CameraSettings()
    cams = sim_rig(list(s.cams), s.width, s.height, s.cam_distance_m, s.cam_height_m, s.cam_separation_deg,
                   s.focal_px, s.distortion)
    return cams if base is None else [placed(c, base) for c in cams]


def standing_person() -> np.ndarray:
    """A standing person [13, 3] (m) of the simulator, pelvis over the origin, feet on the floor."""
    sc = Scenario("coverage", (HumanScript(phases=(stand(1.0),), start_distance=0.0),),
                  azimuth_jitter_deg=0.0, distance_jitter_m=0.0)
    pose = ScriptedMotion(sc, 0, 0).pose_at(0.0)
    return pose - np.r_[pose[HIPS, :2].mean(axis=0), 0.0]


def views_seeing(people: np.ndarray, cameras: list[PinholeCamera]) -> np.ndarray:
    """Cameras [N] that see each of N people [N, 13, 3] well enough for a viewing ray."""
    n, j = people.shape[:2]
    flat = people.reshape(-1, 3)
    return sum((c.project(flat)[2].reshape(n, j).sum(axis=1) >= MIN_RAY_JOINTS).astype(int) for c in cameras)


def coverage_grid(cameras: list[PinholeCamera], base: BasePose, extent_m: float, step_m: float,
                  person: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Views [n, n] seeing a standing person on each floor cell of the robot base frame (x, y in
    [-extent, extent], row = y), and the cells' distance from the base [n, n]."""
    person = standing_person() if person is None else person
    xs = np.arange(-extent_m, extent_m + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, xs)
    cells = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    people_base = person[None] + cells[:, None, :]
    people_world = base.to_world(people_base.reshape(-1, 3)).reshape(people_base.shape)
    return views_seeing(people_world, cameras).reshape(gx.shape), np.hypot(gx, gy)


def summary(grid: np.ndarray, dist: np.ndarray, radius_m: float) -> dict[str, float | None]:
    """Shares of the disc of ``radius_m`` seen by 2 / 1 / 0 views, and how far from the base the two-view
    and any-view areas reach without a gap (None: no gap inside the map)."""
    disc = dist <= radius_m
    share = {f"{name}_pct": round(100.0 * float((grid[disc] == v).sum()) / max(int(disc.sum()), 1), 1)
             for name, v in (("both", 2), ("one", 1), ("none", 0))}
    not_both, unseen = dist[grid < 2], dist[grid == 0]
    return {**share, "radius_m": radius_m,
            "two_view_radius_m": round(float(not_both.min()), 2) if not_both.size else None,
            "any_view_radius_m": round(float(unseen.min()), 2) if unseen.size else None}


def plot(grid: np.ndarray, extent_m: float, cameras: list[PinholeCamera], base: BasePose, radius_m: float,
         path: Path, title: str, marks: Sequence[tuple[np.ndarray, str, str, str]] = ()) -> None:
    """The map in the robot base frame; ``marks``: (points [N, 2], marker, colour, label) drawn over it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    fig, ax = plt.subplots(figsize=(7, 6.5))
    ax.imshow(grid, origin="lower", extent=(-extent_m, extent_m, -extent_m, extent_m),
              cmap=ListedColormap(["#f2f2f2", "#f4c27a", "#8fc98f"]), vmin=0, vmax=2)
    ax.add_patch(plt.Circle((0.0, 0.0), radius_m, fill=False, ls="--", color="k", label=f"{radius_m} m from the base"))
    ax.plot(0, 0, "ks", ms=8, label="robot base")
    for c in cameras:
        o = base.to_base((-c.R.T @ c.t)[None])[0]
        ax.plot(o[0], o[1], "b^", ms=9)
        ax.annotate(c.cam, o[:2], textcoords="offset points", xytext=(6, 6), color="b")
    for pts, marker, colour, label in marks:
        ax.plot(pts[:, 0], pts[:, 1], marker, color=colour, ms=6, mfc="none", ls="none", label=label)
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_xlabel("x (m, robot base frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration", default="", help="calibration file (.yaml/.yml/.json); default: the SIMULATED rig")
    ap.add_argument("--robot-base", default=IDENTITY_SPEC,
                    help="the robot base's pose in the calibration's world, 'x y z roll pitch yaw' (m, rad)")
    ap.add_argument("--radius", type=float, default=2.0, help="report the disc of this radius round the base (m)")
    ap.add_argument("--extent", type=float, default=5.0, help="half-width of the map (m)")
    ap.add_argument("--step", type=float, default=0.1, help="map resolution (m)")
    ap.add_argument("--out", type=Path, default=Path("out/coverage.png"), help="the map (PNG); figures: stdout")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        base = parse_base_pose(args.robot_base)
        cameras = load_calibration(args.calibration) if args.calibration else sim_cameras(base)
    except (CalibrationFileError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    source = args.calibration or "SIMULATED rig of make run"
    grid, dist = coverage_grid(cameras, base, args.extent, args.step)
    fig = summary(grid, dist, args.radius)
    plot(grid, args.extent, cameras, base, args.radius, args.out,
         f"{source}: grey no view, orange one, green both (standing person)")
    json.dump({"source": source, **fig}, sys.stdout)
    sys.stdout.write("\n")
    log.info("within %.1f m of the base: both views %.1f %%, one %.1f %%, none %.1f %%; both views reach %s m, "
             "some view %s m from the base; map: %s", args.radius, fig["both_pct"], fig["one_pct"], fig["none_pct"],
             fig["two_view_radius_m"], fig["any_view_radius_m"], args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
