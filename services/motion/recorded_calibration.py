"""tau_mot from a raw wire recording of *your own* chain: the real-camera counterpart of chain_calibration.

The shipped taus hold only for inputs exchangeable with their calibration windows (the training's input
simulation, or the simulated camera + 2D detector chain). A deployment with real cameras, another
detector or another rig feeds the motion service other noise, so it records its own in-distribution
session (people working normally, nothing staged) and takes the conformal (1 - eps_OOD) quantile of
SLU_mot there:

    python -m services.viewer record --record-keys 'hrc/pose/**' --out id_session.mcap  # pipeline running
    python -m services.motion.recorded_calibration id_session.mcap [more.mcap ...] --out my_tau.json \\
        [--holdout other.mcap]

then start the motion service with ``HRC_MOTION_SLU_TAU=my_tau.json`` (``--slu-tau``). Which windows:
per person (``hrc/pose/<human>/pose3d``), poses are placed on the motion service's tick grid by
capture stamp (a slot with no pose, a rejected payload or an invalid pose breaks the window, exactly as
Algorithm 1's validity buffer does); every ``stride``-th window whose K_I poses are all valid is scored,
as chain_calibration does. Overlapping windows of one session are not independent, so the guarantee is
only as good as the session is representative: ``--holdout`` (a second session) measures the realised
false-alarm rate. The recording must be disjoint from the SLU basis's GGN data (it is: that is H3.6M).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zenoh

from services.motion.chain_calibration import all_valid_windows, window_scores
from services.motion.config import MotionSettings
from services.motion.service import MAX_CATCH_UP_TICKS, pose_is_valid
from services.motion.slu_motion import DEFAULT_BASIS_PATH, EPS_OOD, MotionSluScorer, basis_id, build_slu_scorer
from services.viewer.recording import read
from shared import keys
from shared.codec import decode
from shared.errors import WireError
from shared.joints import NUM_JOINTS
from shared.messages import Pose3D
from shared.metrics import Counters
from shared.ood_threshold import OodThreshold, calibrate_threshold

log = logging.getLogger(__name__)


@dataclass
class Track:
    """One person's recorded poses on the tick grid: joints [T, J, 3], covs [T, J, 3, 3], valid [T]."""

    joints: np.ndarray
    covs: np.ndarray
    valid: np.ndarray
    duplicates: int = 0  # poses within half a period of the last ticked one (the service counts them as late)


@dataclass
class Recording:
    tracks: dict[str, Track] = field(default_factory=dict)
    counters: Counters = field(default_factory=Counters)


_POSE3D = zenoh.KeyExpr(keys.ALL_POSE3D)


def is_pose3d_key(key: str) -> bool:
    return _POSE3D.intersects(zenoh.KeyExpr(key))


def tick_slots(stamps: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The motion service's tick of each pose (sorted capture stamps): a pose within half a period of the
    last ticked one is late (it does not tick); otherwise it ticks ``round(gap x rate)`` slots later, the
    slots between being missing (at most MAX_CATCH_UP_TICKS, as the service's gap ticks). Relative to the
    last pose, not to the first, so a camera clock that drifts from the nominal rate opens no false gaps."""
    slots = np.zeros(len(stamps), dtype=np.int64)
    late = np.zeros(len(stamps), dtype=bool)
    slot, last = 0, float(stamps[0])
    for i in range(1, len(stamps)):
        if stamps[i] < last + 0.5 / rate_hz:
            late[i], slots[i] = True, slot
            continue
        slot += min(max(round((stamps[i] - last) * rate_hz), 1), MAX_CATCH_UP_TICKS)
        slots[i], last = slot, float(stamps[i])
    return slots, late


def recorded_tracks(path: str | Path, rate_hz: float, max_joint_var_m2: float,
                    humans: tuple[str, ...] = ()) -> Recording:
    """Pose3D messages of a raw MCAP recording, per person, on the motion service's ticks (``tick_slots``).
    Rejected payloads are counted and logged and stay missing (never valid)."""
    rec = Recording()
    per_human: dict[str, list[Pose3D]] = {}
    for r in read(path):
        if not is_pose3d_key(r.key):
            continue
        human = keys.chunk(r.key, 2)
        if humans and human not in humans:
            continue
        try:
            msg = decode(Pose3D, r.payload)
        except WireError as exc:
            rec.counters.reject(exc.reason, r.key, str(exc), log)
            continue
        if msg.human != human:
            rec.counters.reject("key", r.key, f"payload human {msg.human!r}", log)
            continue
        per_human.setdefault(human, []).append(msg)
        rec.counters.inc(f"source.{msg.source}")
    for human, msgs in per_human.items():
        msgs.sort(key=lambda m: m.stamp)
        slots, late = tick_slots(np.array([m.stamp for m in msgs]), rate_hz)
        n = int(slots[-1]) + 1
        track = Track(np.full((n, NUM_JOINTS, 3), np.nan), np.full((n, NUM_JOINTS, 3, 3), np.nan),
                      np.zeros(n, dtype=bool), duplicates=int(late.sum()))
        for slot, m, is_late in zip(slots, msgs, late, strict=True):
            if is_late:
                continue
            if pose_is_valid(m, max_joint_var_m2):
                track.joints[slot], track.covs[slot], track.valid[slot] = m.joints, m.covs, True
            else:
                rec.counters.inc("poses.invalid")  # OOD-flagged by the 2D stage, or variances out of bounds
        rec.tracks[human] = track
        rec.counters.inc("poses", len(msgs))
        rec.counters.inc("slots.missing", int(n - (~late).sum()))
    return rec


def recorded_scores(recording: Recording, slu: MotionSluScorer, stride: int) -> np.ndarray:
    """SLU_mot of every ``stride``-th all-valid window of every recorded person."""
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    for track in recording.tracks.values():
        p, c = all_valid_windows(track.joints, track.covs, track.valid, slu.core.cfg.k_in, stride)
        poses += p
        covs += c
    return window_scores(poses, covs, slu)


def exceedance_interval(n_over: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson interval of a false-alarm rate (the holdout's windows overlap: read it as optimistic)."""
    if n == 0:
        return 0.0, 1.0
    p = n_over / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(mid - half, 0.0), min(mid + half, 1.0)


def calibrate_from_recordings(paths: list[Path], slu: MotionSluScorer, scorer_id: str, settings: MotionSettings,
                              stride: int, humans: tuple[str, ...] = (), eps: float = EPS_OOD) -> OodThreshold:
    """The conformal (1 - eps) quantile of SLU_mot over the all-valid windows of every recording."""
    recs = [recorded_tracks(p, settings.rate_hz, settings.max_joint_var_m2, humans) for p in paths]
    for p, r in zip(paths, recs, strict=True):
        log.info("%s: %s", p, {**r.counters.snapshot(), "duplicates": sum(t.duplicates for t in r.tracks.values())})
    scores = np.concatenate([recorded_scores(r, slu, stride) for r in recs])
    people = sum(len(r.tracks) for r in recs)
    ticks = sum(len(t.valid) for r in recs for t in r.tracks.values())
    names = ", ".join(Path(p).name for p in paths)
    return calibrate_threshold(scores, eps, scorer_id=scorer_id,
                               calibration=f"recording(s) {names}: {people} person track(s), {ticks} ticks at "
                                           f"{settings.rate_hz:g} Hz, {len(scores)} all-valid windows "
                                           f"(stride {stride})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", type=Path, nargs="+",
                    help="raw wire MCAP(s) (python -m services.viewer record) of in-distribution sessions")
    ap.add_argument("--out", type=Path, required=True, help="tau artefact to write (give it to --slu-tau)")
    ap.add_argument("--holdout", type=Path, action="append", default=[],
                    help="another ID session's recording (repeatable): its realised false-alarm rate at the new tau")
    ap.add_argument("--model", type=Path, default=None, help="network SLU_mot linearises (default: the shipped f_mot)")
    ap.add_argument("--basis", type=Path, default=DEFAULT_BASIS_PATH)
    ap.add_argument("--human", action="append", default=[], help="only this person's poses (repeatable)")
    ap.add_argument("--stride", type=int, default=5, help="ticks between calibration windows")
    ap.add_argument("--rate-hz", type=float, default=None, help="pose3d rate (default: the motion service's)")
    ap.add_argument("--eps-ood", type=float, default=EPS_OOD)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    settings = MotionSettings(**({"rate_hz": args.rate_hz} if args.rate_hz else {}))
    slu = build_slu_scorer(args.model, args.basis)
    humans = tuple(args.human)
    thr = calibrate_from_recordings(args.recordings, slu, basis_id(args.basis), settings, args.stride, humans,
                                    args.eps_ood)
    if not math.isfinite(thr.tau):
        log.error("%s: %d windows are too few for a conformal (1 - %g) quantile (need >= %d); record longer",
                  ", ".join(map(str, args.recordings)), thr.n_cal, args.eps_ood, math.ceil(1 / args.eps_ood) - 1)
        return 2
    thr.save(args.out)
    log.info("tau_mot = %.6g (rank %d of %d) -> %s (shipped training-input tau %s)", thr.tau, thr.rank, thr.n_cal,
             args.out, f"{slu.tau.tau:.6g}" if slu.tau else "none")
    if args.holdout:
        held = np.concatenate([recorded_scores(recorded_tracks(p, settings.rate_hz, settings.max_joint_var_m2, humans),
                                               slu, args.stride) for p in args.holdout])
        over = int((held > thr.tau).sum())
        lo, hi = exceedance_interval(over, len(held))
        log.info("holdout %s: false alarms %d of %d windows = %.1f %% (95 %% Wilson %.1f-%.1f %%, eps_OOD %g %%)",
                 ", ".join(map(str, args.holdout)), over, len(held), 100 * over / max(len(held), 1), 100 * lo,
                 100 * hi, 100 * args.eps_ood)
    return 0


if __name__ == "__main__":
    sys.exit(main())
