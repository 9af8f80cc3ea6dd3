"""The motion service: pose3d in, Algorithm 1 per person, prediction + occupancy out, every tick.

One tick per pose3d message. A watchdog runs the OOD branch when no pose3d arrived for
``watchdog_periods / rate_hz`` (60 ms at 25 Hz) and then once per period while the input stays
silent, so a dead upstream makes the sets grow (ISO anchor ageing) and finally invalid, never frozen.
Rejected input (malformed, wrong shape, NaN, stale, out of order) is counted by the Inbox and is
simply missing here. Tick stamps: the capture stamp of the pose; a watchdog tick takes the nominal
capture time last + 1/rate; a pose that arrives after the watchdog already used its slot does not
step Algorithm 1 again (M would shift twice in one period), it only refreshes the ISO anchor.
pose2d's roster of each tick (``hrc/roster/pose3d/<instance>``) is relayed on ``hrc/roster/occupancy`` with
the ids this service still holds sets for, so a shield can tell an empty cell from a silent pipeline, and
stops for a listed person without sets: a roster goes out after the poses that arrived before it, and a
departed person's roster before their DELETE: neither transient then looks like a person without sets.
"""
from __future__ import annotations

import collections
import importlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from services.motion.aci import ConformalMonitor
from services.motion.config import MotionSettings
from services.motion.constant_velocity import ConstantVelocityPredictor
from services.motion.iso13855 import Anchor, Iso13855Sets, SphereSets
from services.motion.occupancy_builder import ArtefactRadii, RadiusModel, occupancy_message, predicted_sets
from services.motion.pipeline import Algorithm1, MotionOODScore, StepResult
from services.motion.predictor import Predictor
from shared import keys
from shared.codec import encode
from shared.inbox import Inbox, Received
from shared.joints import NUM_JOINTS
from shared.messages import MotionPrediction, Pose3D, Roster
from shared.service import ServiceContext
from shared.zenoh_session import safety_publisher

WILDCARD = "*"
ROSTER_POLL_S = 0.01  # longest idle wait: a roster is relayed within this (no pose wakes the loop in an empty cell)
ROSTER_PRODUCERS_WINDOW_S = 1.0  # two pose2d instances with rosters this close together are both running
MAX_CATCH_UP_TICKS = 50  # watchdog ticks run back-to-back at most (a stalled process skips the rest)


def _load_object(spec: str) -> Callable[..., object]:
    mod, _, attr = spec.partition(":")
    if not mod or not attr:
        raise ValueError(f"{spec!r} is not 'package.module:factory'")
    return getattr(importlib.import_module(mod), attr)


def make_predictor(s: MotionSettings) -> Predictor:
    """f_mot by name; the learned model is imported only when asked for (ISO runs without torch)."""
    if s.predictor == "constant_velocity":
        pred: Predictor = ConstantVelocityPredictor(s.k_in, s.k_pred, s.dt, s.cv_window, s.cv_accel_psd)
    elif s.predictor == "learned":
        from services.motion.learned_predictor import load_predictor

        pred = load_predictor(s.model_path or None)
    else:
        pred = _load_object(s.predictor)(s)  # type: ignore[assignment]
    if (pred.k_in, pred.k_pred) != (s.k_in, s.k_pred) or not math.isclose(pred.dt, s.dt, rel_tol=1e-6):
        raise ValueError(f"predictor {pred.name} has k_in={pred.k_in} k_pred={pred.k_pred} dt={pred.dt}; "
                         f"settings say k_in={s.k_in} k_pred={s.k_pred} dt={s.dt}: set --k-in/--k-pred/--rate-hz")
    # Probe once: shapes are checked at start, and lazy initialisation happens before the first tick.
    probe = np.zeros((s.k_in, NUM_JOINTS, 3))
    means, covs = pred.predict(probe, np.broadcast_to(np.eye(3) * 1e-4, (s.k_in, NUM_JOINTS, 3, 3)).copy())
    if np.shape(means) != (s.k_pred, NUM_JOINTS, 3) or np.shape(covs) != (s.k_pred, NUM_JOINTS, 3, 3):
        raise ValueError(f"predictor {pred.name} returned shapes {np.shape(means)} / {np.shape(covs)}")
    return pred


def make_slu(s: MotionSettings) -> MotionOODScore | None:
    """SLU_mot hook: 'package.module:factory', factory(settings) -> callable(H poses, H covs) -> score."""
    return _load_object(s.slu)(s) if s.slu else None  # type: ignore[return-value]


def slu_threshold(s: MotionSettings, slu: MotionOODScore | None) -> float:
    """tau_mot: ``--tau-mot`` if given, else the scorer's calibrated artefact (``slu.tau.tau``); a scorer
    without either is refused (an uncalibrated threshold must never gate predictions)."""
    if slu is None:
        return math.inf
    if s.tau_mot is not None:
        return float(s.tau_mot)
    tau = getattr(getattr(slu, "tau", None), "tau", None)
    if tau is None or not math.isfinite(float(tau)):
        raise ValueError(f"SLU scorer {s.slu!r} has no calibrated tau artefact: calibrate it "
                         "(python -m services.motion.slu_motion calibrate) or give --tau-mot")
    return float(tau)


def make_radius_model(s: MotionSettings, predictor: Predictor) -> RadiusModel | None:
    """Conformal radii from the calibration artefact, refused unless it was made for this predictor:
    with ``model_path`` the artefact's model sha256 must match the file, else its model_id the
    predictor's name (a mis-calibrated set must never be published)."""
    if s.mode != "conformal":
        return None
    # The file-hash check applies to the learned model's file; any other predictor must match by name.
    model_file = s.model_path if s.predictor == "learned" and s.model_path else None
    model = ArtefactRadii(s.calibration_path, model_file)
    art = model.artefact
    if model_file is None and art.model_id != predictor.name:
        raise ValueError(f"calibration {model.calibration_id} is for model {art.model_id!r}, the predictor is "
                         f"{predictor.name!r}: recalibrate, or give --model-path to check by file hash")
    k = art.alpha_array().shape[0]
    if k != s.k_pred or not math.isclose(art.dt_s, s.dt, rel_tol=1e-6):
        raise ValueError(f"calibration {model.calibration_id} has K_P={k} dt={art.dt_s}, settings "
                         f"k_pred={s.k_pred} dt={s.dt}")
    return model


def pose_is_valid(msg: Pose3D, max_var: float) -> bool:
    """v_k = 1 only for a non-OOD pose with joints whose variances are within bounds."""
    if msg.ood or msg.joints is None or msg.covs is None:
        return False
    return bool(np.diagonal(msg.covs, axis1=-2, axis2=-1).max() <= max_var)


@dataclass
class Track:
    """Algorithm 1, ISO anchor and tick clock of one person."""

    human: str
    alg: Algorithm1
    pub_pred: zenoh.Publisher
    pub_occ: zenoh.Publisher
    deadline: float  # monotonic time of the next watchdog tick
    anchor: Anchor | None = None
    last_stamp: float | None = None
    seq: int = 0
    last_valid_mono: float = 0.0  # monotonic time of the last valid pose (creation time before one)
    last_seen_mono: float = 0.0  # ... of the last pose3d of any kind: pose2d still reports the person
    last_pose_stamp: float = -math.inf  # capture stamp of the last pose3d of any kind
    expires: bool = True  # tracks found via '*' expire; configured ids persist
    monitor: ConformalMonitor | None = None  # conformal mode: the online drift monitor of its sets
    accept_stamp: float | None = None  # capture stamp of the tick whose prediction M holds
    off_grid_logged: bool = False


@dataclass
class Stats:
    latency_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=2000))
    compute_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=2000))
    ticks: int = 0
    last_ticks: int = 0
    last_log: float = field(default_factory=time.monotonic)


class MotionService:
    """Owns the inbox, the tracks and the publishers; :meth:`run` loops until ``ctx.stop``."""

    def __init__(self, ctx: ServiceContext[MotionSettings]) -> None:
        self.ctx = ctx
        self.s = s = ctx.settings
        self.log: logging.Logger = ctx.log
        self.counters = ctx.counters
        self.predictor = make_predictor(s)
        self.slu = make_slu(s)
        self.tau_mot = slu_threshold(s, self.slu)
        self.radius_model = make_radius_model(s, self.predictor)
        self.iso = Iso13855Sets(s.v_max, s.k_pred, s.dt, chi2_level=s.meas_chi2_level,
                                r_min=s.meas_radius_min_m, max_anchor_age_s=s.max_anchor_age_s)
        self.model_id = self.predictor.name if s.mode == "conformal" else "iso13855"
        self.wildcard = WILDCARD in s.humans
        self.tracks: dict[str, Track] = {}
        self.stats = Stats()
        self.inbox: Inbox[Pose3D] = Inbox(ctx.session, keys.ALL_POSE3D, Pose3D, ctx.counters,
                                          max_age_s=s.max_pose_age_s, queue=s.queue, name="pose3d",
                                          logger=ctx.log, key_of=lambda m: keys.pose3d(m.human))
        self.rosters: Inbox[Roster] = Inbox(ctx.session, keys.ALL_POSE_ROSTERS, Roster, ctx.counters,
                                            max_age_s=s.max_pose_age_s, queue=s.queue, name="roster", logger=ctx.log)
        self.pub_roster = safety_publisher(ctx.session, keys.OCCUPANCY_ROSTER)
        self.roster_seq = 0
        self.roster_producers: dict[str, float] = {}  # pose2d instance -> monotonic time of its last roster
        self._several_logged = -math.inf
        now = time.monotonic()
        for h in s.humans:
            if h != WILDCARD:
                self._track(h, now).expires = False
        self.log.info("start predictor=%s mode=%s humans=%s K_I=%d K_P=%d N_req=%d watchdog=%.0f ms v_max=%.2f "
                      "slu=%s tau_mot=%.6g hold_last_pose=%s", self.predictor.name, s.mode, s.humans, s.k_in,
                      s.k_pred, s.n_req, 1e3 * s.watchdog_s, s.v_max, s.slu or "off", self.tau_mot, s.hold_last_pose)

    def _track(self, human: str, now: float) -> Track:
        t = Track(human, Algorithm1(self.predictor, self.s.n_req, slu=self.slu, tau_mot=self.tau_mot,
                                      hold_last_pose=self.s.hold_last_pose, hold_cov_m2=self.s.hold_cov_m2),
                  safety_publisher(self.ctx.session, keys.prediction(human)),
                  safety_publisher(self.ctx.session, keys.occupancy(human)),
                  deadline=now + self.s.watchdog_s, last_valid_mono=now, last_seen_mono=now)
        if self.radius_model is not None and self.s.aci_monitor:
            t.monitor = ConformalMonitor(self.radius_model.epsilon, self.s.k_pred, self.s.dt, window=self.s.aci_window)
        self.tracks[human] = t
        return t

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        self.ctx.ready()  # models, scorer and calibration are loaded: only now does the shield see motion alive
        next_stats = time.monotonic() + self.s.stats_every_s
        try:
            while not self.ctx.stop.is_set():
                now = time.monotonic()
                wake = min([t.deadline for t in self.tracks.values()] + [now + ROSTER_POLL_S, next_stats])
                rec = self.inbox.get(max(wake - now, 0.0))
                if rec is not None:
                    self.on_pose(rec)
                self.drain_poses()  # first: a queued pose must not lose its slot to the watchdog
                self.watchdog(time.monotonic())
                roster = self.rosters.get(0.0)
                while roster is not None:
                    self.drain_poses()  # the poses of its tick arrived before it: their tracks exist when it goes out
                    self.on_roster(roster)
                    roster = self.rosters.get(0.0)
                if time.monotonic() >= next_stats:
                    self.log_stats()
                    next_stats += self.s.stats_every_s
        finally:
            self.log_stats()
            self.inbox.undeclare()
            self.rosters.undeclare()
            self.pub_roster.undeclare()

    def drain_poses(self) -> None:
        rec = self.inbox.get(0.0)
        while rec is not None:
            self.on_pose(rec)
            rec = self.inbox.get(0.0)

    def on_roster(self, rec: Received[Roster]) -> None:
        """Relay a pose2d roster, unless several pose2d instances publish rosters: each covers only the people
        it tracks, so one instance's roster would delete the other's people here and tell the shield the cell
        is empty while they stand in it. Then nothing is relayed (a shield that had rosters stops, reason
        ``roster``; one that never had any stops on an empty cell) until one instance has been alone for
        :data:`ROSTER_PRODUCERS_WINDOW_S`."""
        producer = keys.chunk(rec.key, 3)
        self.roster_producers[producer] = rec.t_rx_mono
        active = sorted(p for p, t in self.roster_producers.items() if rec.t_rx_mono - t <= ROSTER_PRODUCERS_WINDOW_S)
        if len(active) > 1:
            self.counters.inc("roster.several_producers")
            if rec.t_rx_mono - self._several_logged >= 10.0:
                self._several_logged = rec.t_rx_mono
                self.log.error("rosters from several pose2d instances %s: none is relayed (each covers only its own "
                               "people), so the shield cannot run the robot in an empty cell", active)
            return
        self.relay_roster(rec.msg)

    def relay_roster(self, msg: Roster) -> None:
        """pose2d's roster for the shield: its ids plus every person this service still holds sets for,
        so an empty roster here means no key is left. A person pose2d no longer lists in a roster newer
        than their last pose3d has left its tracks (pose2d dropped them ``track_expire_s`` after the
        cameras last saw them, or merged them into another id): their keys are deleted now, without
        waiting for this service's own ``track_expire_s`` (which remains for a pose2d gone silent)."""
        listed = set(msg.humans)
        left = [h for h, t in self.tracks.items() if t.expires and h not in listed and msg.stamp > t.last_pose_stamp]
        humans = sorted(listed | (set(self.tracks) - set(left)))
        # The roster goes out before the deletes: a shield stops for a listed person without an occupancy.
        self.pub_roster.put(encode(Roster(seq=self.roster_seq, stamp=msg.stamp, humans=humans,
                                          unaccounted=msg.unaccounted, source=msg.source,
                                          blind_views=msg.blind_views)))
        self.roster_seq += 1
        self.counters.inc("published.roster")
        for human in left:
            track = self.tracks[human]
            self._drop(human, track)
            self.counters.inc("tracks.left")
            self.log.info("human %s left: not in pose2d's roster of %.3f (last pose3d %.3f)", human, msg.stamp,
                          track.last_pose_stamp)

    def on_pose(self, rec: Received[Pose3D]) -> None:
        msg = rec.msg
        track = self.tracks.get(msg.human)
        if track is None:
            if not self.wildcard:
                self.counters.inc("ignored.pose3d")
                return
            track = self._track(msg.human, rec.t_rx_mono)
            self.log.info("tracking human %s", msg.human)
        track.last_seen_mono = rec.t_rx_mono
        track.last_pose_stamp = max(track.last_pose_stamp, msg.stamp)
        stamp = msg.stamp
        if track.last_stamp is not None:
            n = round((stamp - track.last_stamp) * self.s.rate_hz)
            for _ in range(1, min(n, MAX_CATCH_UP_TICKS)):  # frames that never arrived
                self.tick(track, track.last_stamp + self.s.dt, None, None, False, None, publish=False)
                self.counters.inc("ticks.gap")
        valid = pose_is_valid(msg, self.s.max_joint_var_m2)
        if valid:  # the ISO anchor: last measured pose at its own capture stamp
            track.anchor = self.iso.anchor(msg.joints, msg.covs, msg.stamp)
            track.last_valid_mono = rec.t_rx_mono
        else:
            self.counters.inc("pose3d.ood")
        if track.last_stamp is not None and stamp < track.last_stamp + 0.5 * self.s.dt:
            # The watchdog already ran this frame's slot as OOD. Stepping again would shift M twice
            # for one frame period (its slots would no longer match their times) and put one frame
            # into H twice; the pose still refreshes the ISO anchor used by the next tick.
            self.counters.inc("late.pose3d")
            track.deadline = rec.t_rx_mono + self.s.watchdog_s
            return
        self.tick(track, stamp, msg.joints, msg.covs, valid, rec.t_rx_mono)
        track.deadline = rec.t_rx_mono + self.s.watchdog_s

    def expire(self, now: float) -> None:
        """A person gone for ``track_expire_s`` (its sets invalid since ``max_anchor_age_s``) leaves:
        DELETE on its keys tells every consumer, which then stops holding its last sets. Gone means no
        pose3d at all: a person pose2d keeps reporting as OOD is still there, and keeps its key with
        invalid sets (deleting it would let a shield decide on the other people alone)."""
        for human, track in list(self.tracks.items()):
            if track.expires and now - track.last_seen_mono > self.s.track_expire_s:
                self._drop(human, track)
                self.counters.inc("tracks.expired")
                self.log.info("human %s expired: no pose3d for %.1f s (last valid pose %.1f s ago)", human,
                              now - track.last_seen_mono, now - track.last_valid_mono)

    def _drop(self, human: str, track: Track) -> None:
        track.pub_occ.delete()
        track.pub_pred.delete()
        track.pub_occ.undeclare()
        track.pub_pred.undeclare()
        del self.tracks[human]

    def watchdog(self, now: float) -> None:
        self.expire(now)
        for track in self.tracks.values():
            n = 0
            while track.deadline <= now and n < MAX_CATCH_UP_TICKS:
                stamp = time.time() if track.last_stamp is None else track.last_stamp + self.s.dt
                self.tick(track, stamp, None, None, False, None, missing=True)
                self.counters.inc("ticks.watchdog")
                track.deadline += self.s.dt
                n += 1
            if track.deadline <= now:
                self.counters.inc("watchdog.skipped")
                track.deadline = now + self.s.dt

    def slot_slip(self, track: Track, stamp: float, m_age: int) -> float:
        """How far (s) a shifted prediction's slots are from the times they are published for: M moves one
        slot per tick, but the ticks' capture stamps need not be exactly ``dt`` apart (jitter, or cameras at
        another rate than ``rate_hz``). The sets grow by v_max times this, as between steps."""
        if m_age == 0 or track.accept_stamp is None:
            return 0.0
        slip = abs(stamp - track.accept_stamp - m_age * self.s.dt)
        if slip > 0.5 * self.s.dt:
            self.counters.inc("timing.off_grid")
            if not track.off_grid_logged:
                track.off_grid_logged = True
                self.log.warning("human %s: pose3d stamps %.0f ms off the %.0f Hz tick grid after %d shifts; "
                                 "do the cameras run at rate_hz?", track.human, 1e3 * slip, self.s.rate_hz, m_age)
        return slip

    # ------------------------------------------------------------------ one tick
    def tick(self, track: Track, stamp: float, pose: np.ndarray | None, cov: np.ndarray | None,
             valid: bool, t_rx_mono: float | None, publish: bool = True, missing: bool = False) -> StepResult:
        t0 = time.monotonic()
        res = track.alg.step(pose, cov, valid)
        track.last_stamp = stamp
        if res.accepted:
            track.accept_stamp = stamp
        self.counters.inc("ticks")
        self.counters.inc("ticks.accepted" if res.accepted else "ticks.shifted" if res.predicted else "ticks.filling")
        if res.predicted and res.motion_ood:
            self.counters.inc("ticks.motion_ood")  # SLU_mot above tau_mot (its live false-alarm rate, if ID)
        if not publish:
            return res
        iso = self.iso.sets(stamp, track.anchor, NUM_JOINTS)
        epsilon, cal_id, fallback, sets = None, "", False, iso
        if self.radius_model is not None:
            slip = self.slot_slip(track, stamp, res.m_age)
            built = predicted_sets(iso, res.means, res.covs, self.radius_model, res.m_age, iso_cap=self.s.iso_cap,
                                   grow_m=self.s.v_max * slip)
            sets, fallback = built.sets, built.fallback
            epsilon, cal_id = self.radius_model.epsilon, self.radius_model.calibration_id
        flags = [keys.INPUT_MISSING] if missing else []
        if track.monitor is not None:
            flags += self.monitor_tick(track.monitor, stamp, pose if res.pose_valid else None, res, sets, fallback)
        occ = occupancy_message(track.human, track.seq, stamp, sets, mode=self.s.mode, v_max=self.s.v_max,
                                model_id=self.model_id, epsilon=epsilon, calibration_id=cal_id,
                                fallback=fallback, ood=not (res.pose_valid and not res.motion_ood), flags=flags)
        track.pub_occ.put(encode(occ))
        t_pub = time.monotonic()
        valid_slots = res.valid
        pred = MotionPrediction(
            seq=track.seq, stamp=stamp, human=track.human, dt=self.s.dt,
            means=np.where(valid_slots[:, None, None], res.means, 0.0),
            covs=np.where(valid_slots[:, None, None, None], res.covs, 0.0),
            valid=valid_slots, accepted=res.accepted, pose_valid=res.pose_valid, motion_ood=res.motion_ood,
            ood_score=res.score if res.score is not None and math.isfinite(res.score) else None,
            predictor=self.predictor.name)
        track.pub_pred.put(encode(pred))
        track.seq += 1
        self.counters.inc("published.occupancy")
        self.counters.inc("published.prediction")
        self.stats.ticks += 1
        self.stats.compute_ms.append(1e3 * (time.monotonic() - t0))
        if t_rx_mono is not None:
            self.stats.latency_ms.append(1e3 * (t_pub - t_rx_mono))
        return res

    def monitor_tick(self, monitor: ConformalMonitor, stamp: float, pose: np.ndarray | None, res: StepResult,
                     sets: SphereSets, fallback: bool) -> list[str]:
        """The measured pose scores the earlier predictions' sets for this stamp; a fresh prediction whose
        sets are all conformal (no ISO fallback step) is recorded. Returns the monitor's flags."""
        was = monitor.flag
        if pose is not None:
            monitor.observe(stamp, pose)
        if res.accepted and not fallback:
            monitor.record(stamp, sets.centers[1:], sets.radii[1:])
        if monitor.flag and not was:
            self.counters.inc("aci.drift_raised")
        return monitor.flags

    def log_stats(self) -> None:
        st = self.stats
        lat = np.fromiter(st.latency_ms, float) if st.latency_ms else np.zeros(1)
        comp = np.fromiter(st.compute_ms, float) if st.compute_ms else np.zeros(1)
        now = time.monotonic()
        rate = (st.ticks - st.last_ticks) / max(now - st.last_log, 1e-9)
        st.last_ticks, st.last_log = st.ticks, now
        self.log.info(
            "stats ticks=%d (%.1f/s) latency_ms rx->occupancy p50=%.2f p99=%.2f max=%.2f; tick_ms p50=%.2f "
            "p99=%.2f; humans=%s", st.ticks, rate, np.percentile(lat, 50), np.percentile(lat, 99), lat.max(),
            np.percentile(comp, 50), np.percentile(comp, 99), sorted(self.tracks))
        for human, track in sorted(self.tracks.items()):
            if track.monitor is not None and track.monitor.n_completed:
                m = track.monitor.status()
                self.log.info("aci %s: certified-set miss rate %.4f over %d predictions (epsilon %g, p=%.2g), adaptive "
                              "scale max %.2f, flag %s", human, m.miss_rate, m.n_window, track.monitor.epsilon,
                              m.p_value, max(m.adaptive_scale), m.reason or "none")


def run(ctx: ServiceContext[MotionSettings]) -> None:
    MotionService(ctx).run()
