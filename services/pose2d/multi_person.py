"""Several people: one tick's detections in two views -> one Pose3D per tracked human id.

Order: pair the views' people (association.py: epipolar consistency, with the tracks' predictions
breaking ghost ambiguities), triangulate each pair (stereo_pose.py), assign the 3D people to tracks
(tracking.py). A live track nobody was assigned to gets an OOD ``missing_person`` pose under its id
until it expires, so the motion service keeps growing its ISO set from the last valid pose. A person
seen in one view only is such a missing person (one view cannot give 3D), but its viewing ray keeps the
nearest track alive for as long as the view sees it (single_view.py), so its occupancy key is not deleted.
A person seen in one view only whom no track explains gets a provisional track (if its ray crosses the
guard zone, ``single_view_zone``), published as OOD ``single_view`` until both views see the person, who
then keeps that id, or until it expires. A pair whose triangulation failed gives its two rays the same way.
"""
from __future__ import annotations

import logging

from services.pose2d.association import CrossViewAssociator, mirrored
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.single_view import GuardZone, ViewRay, viewing_ray
from services.pose2d.stereo_pose import StereoPoseEstimator
from services.pose2d.tracking import Observation, PersonTracker, centroid
from shared.messages import Calibration, CameraModel, Pose3D
from shared.metrics import Counters

UNASSIGNED = "_unassigned"  # placeholder id of a pose before the tracker names it (never published)


class MultiPersonEstimator:
    """Association, triangulation and tracking of every person in a stereo tick."""

    def __init__(self, calibration: Calibration, settings: Pose2DSettings, counters: Counters,
                 logger: logging.Logger | None = None) -> None:
        self.s = settings
        self.counters = counters
        self.log = logger or logging.getLogger(__name__)
        self.stereo = StereoPoseEstimator(calibration, settings, counters, self.log)
        self.cams = self.stereo.cams
        self.associator = CrossViewAssociator(self.stereo.cam1, self.stereo.cam2, gate=settings.assoc_gate,
                                              min_confidence=settings.min_confidence, lr_check=settings.lr_check)
        guard = GuardZone.parse(settings.single_view_zone) if settings.single_view_guard else None
        self.unaccounted = 0  # detections of the last tick that reached no published id (Roster.unaccounted)
        self.tracker = PersonTracker(settings.track_gate_m, settings.track_gate_speed_mps, settings.track_expire_s,
                                     prefix=settings.track_prefix, guard=guard)

    def estimate(self, tick: StereoInput, dets: dict[str, list[Detection2D]], source: str) -> list[Pose3D]:
        """Poses of every live track at this tick (sorted by id); a track's first pose may be OOD."""
        v1, v2 = dets.get(self.cams[0], []), dets.get(self.cams[1], [])
        pairs, un1, un2 = self.associator.associate(
            v1, v2, self.tracker.predicted(tick.stamp),
            self.tracker.references(tick.stamp, self.s.lr_reference_max_age_s))
        if un1 or un2:
            self.counters.inc("association.single_view", len(un1) + len(un2))
        poses: list[Pose3D] = []
        obs: list[Observation] = []
        for p in pairs:
            d2 = mirrored(v2[p.i2]) if p.mirrored else v2[p.i2]
            extra = ("lr_swap_suspected",) if p.mirrored else ("lr_ambiguous",) if p.ambiguous else ()
            if p.decided_by != "gate":
                self.counters.inc(f"association.lr_{p.decided_by}")
            if extra:
                self.counters.inc(f"association.{extra[0]}")
            pose = self.stereo.estimate_pair(tick, v1[p.i1], d2, UNASSIGNED, source, extra)
            poses.append(pose)
            # the left/right reference: a valid pose, or one OOD only because its swap was found and corrected
            reference = pose.joints is not None and set(pose.ood_reason.split(",")) <= {"", "lr_swap_suspected"}
            obs.append(Observation(centroid(pose.joints) if pose.joints is not None else None,
                                   pose.joints if reference else None))
        rays = self._rays(v1, un1, self.stereo.cam1) + self._rays(v2, un2, self.stereo.cam2)
        # A pair whose triangulation failed is two views of someone with no 3D: its rays, like a one-view
        # person's, keep the track they sight, are explained by a track matched this tick, or start a
        # provisional track (guard), instead of the person being dropped while others keep the robot going.
        failed = [self._rays(v1, [p.i1], self.stereo.cam1) + self._rays(v2, [p.i2], self.stereo.cam2)
                  if pose.joints is None else [] for p, pose in zip(pairs, poses)]
        failed_rays = [r for rs in failed for r in rs]
        if failed_rays:
            self.counters.inc("tracking.failed_pair_rays", len(failed_rays))
        step = self.tracker.step(tick.stamp, obs, rays + failed_rays)
        self.unaccounted = (len(un1) + len(un2) - len(rays)) + step.unguarded  # too weak to place; no guard
        if step.single_view:
            self.counters.inc("tracking.single_view", len(step.single_view))
        for tid in step.started:
            self.counters.inc("tracking.started")
            self.log.info("track %s started at seq=%d", tid, tick.seq)
        for tid in step.provisional_started:
            self.counters.inc("tracking.provisional_started")
            self.log.info("track %s started at seq=%d as provisional: a person seen in one view only", tid, tick.seq)
        for tid in step.promoted:
            self.counters.inc("tracking.promoted")
            self.log.info("track %s triangulated at seq=%d (was provisional)", tid, tick.seq)
        for tid in step.merged:
            self.counters.inc("tracking.provisional_merged")
            self.log.info("provisional track %s merged at seq=%d: a triangulated person's track explains it", tid,
                          tick.seq)
        if step.outside_zone:
            self.counters.inc("tracking.single_view_outside_zone", step.outside_zone)
        for tid in step.expired:
            self.counters.inc("tracking.expired")
            self.log.info("track %s expired at seq=%d (unseen for > %.2f s)", tid, tick.seq, self.s.track_expire_s)
        out: list[Pose3D] = []
        for pose, tid, its_rays in zip(poses, step.ids, failed):
            if tid is None:  # no 3D at all (failed triangulation): its rays went to the tracker, if it had any
                self.counters.inc("tracking.dropped")
                self.unaccounted += int(not its_rays)
                continue
            out.append(pose.model_copy(update={"human": tid}))
        for tid in step.missing:
            where = "sighted by a viewing ray" if tid in step.single_view else "not seen in both views"
            out.append(self.stereo.ood_pose(tick, tid, source, "missing_person", None, detail=f"track {tid} {where}"))
        for tid in step.provisional:
            out.append(self.stereo.ood_pose(tick, tid, source, "single_view", None,
                                            detail=f"track {tid} seen in one view only, not triangulated yet"))
        return sorted(out, key=lambda p: p.human)

    def _rays(self, view: list[Detection2D], unpaired: list[int], cam: CameraModel) -> list[ViewRay]:
        rays = [viewing_ray(cam, view[i], self.s.min_confidence) for i in unpaired]
        return [r for r in rays if r is not None]
