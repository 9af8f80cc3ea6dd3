"""tau_mot from a raw wire recording (services/motion/recorded_calibration.py): which windows it takes,
what it does with bad or missing poses, and that the quantile is the live scorer's."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from services.motion.chain_calibration import window_scores
from services.motion.config import MotionSettings
from services.motion.recorded_calibration import (
    calibrate_from_recordings,
    exceedance_interval,
    main,
    recorded_tracks,
)
from services.motion.slu_motion import DEFAULT_BASIS_PATH, basis_id, build_slu_scorer
from services.viewer.recording import WireFile
from shared import keys
from shared.codec import encode
from shared.messages import Pose3D
from shared.ood_threshold import conformal_quantile

T0 = 1.7e9
BASE = np.array([[0.0, 0.0, 1.6], [0.1, 0.0, 1.4], [-0.1, 0.0, 1.4], [0.2, 0.0, 1.2], [-0.2, 0.0, 1.2],
                 [0.25, 0.0, 1.0], [-0.25, 0.0, 1.0], [0.1, 0.0, 0.95], [-0.1, 0.0, 0.95], [0.1, 0.0, 0.5],
                 [-0.1, 0.0, 0.5], [0.1, 0.0, 0.05], [-0.1, 0.0, 0.05]])
MISSING = (60, 61, 62)  # never arrived
OOD = 100  # arrived flagged OOD by the 2D stage
MALFORMED = 120  # arrived, but not a Pose3D
WRONG_HUMAN = 130  # arrived on h0's key with another person's id


def person(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A person walking along x at 0.5 m/s with a swaying arm (joints [n, 13, 3]) and small covariances."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None, None] * 0.04
    joints = BASE[None] + np.array([0.5, 0.0, 0.0]) * t
    joints[:, 5, 2] += 0.2 * np.sin(3.0 * t[:, 0, 0])
    joints = joints + rng.normal(0.0, 0.01, joints.shape)
    covs = np.broadcast_to(np.eye(3) * 1e-4, (n, 13, 3, 3)).copy()
    return joints, covs


def write_session(path: Path, n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    joints, covs = person(n, seed)
    f = WireFile(path)
    key = keys.pose3d("h0")
    for i in range(n):
        stamp = T0 + 0.04 * i
        if i in MISSING:
            continue
        if i == MALFORMED:
            payload = b"\x93not a pose"
        elif i == OOD:
            payload = encode(Pose3D(seq=i, stamp=stamp, human="h0", ood=True, ood_reason="simulated", source="test"))
        else:
            who = "h1" if i == WRONG_HUMAN else "h0"
            payload = encode(Pose3D(seq=i, stamp=stamp, human=who, joints=joints[i], covs=covs[i], ood=False,
                                    source="test"))
        f.add(key, payload, int(stamp * 1e9))
        if i == 200:  # the same frame twice: the first one keeps the slot, as in the motion service
            f.add(key, encode(Pose3D(seq=i, stamp=stamp + 0.001, human="h0", joints=joints[i] + 1.0, covs=covs[i],
                                     ood=False, source="test")), int(stamp * 1e9) + 1)
    f.add(keys.occupancy("h0"), b"ignored", int(T0 * 1e9))  # other keys of the wire are not poses
    f.close()
    return joints, covs


def test_poses_land_on_the_tick_grid_and_bad_ones_stay_missing(tmp_path: Path) -> None:
    joints, _ = write_session(tmp_path / "s.mcap")
    rec = recorded_tracks(tmp_path / "s.mcap", 25.0, MotionSettings().max_joint_var_m2)
    track = rec.tracks["h0"]
    assert list(rec.tracks) == ["h0"] and len(track.valid) == 300
    assert np.flatnonzero(~track.valid).tolist() == [*MISSING, OOD, MALFORMED, WRONG_HUMAN]
    assert np.isnan(track.joints[~track.valid]).all()
    np.testing.assert_array_equal(track.joints[track.valid], joints[track.valid])  # incl. slot 200's first pose
    counters = rec.counters.snapshot()
    assert track.duplicates == 1 and counters["rejected.key"] == 1 and sum(
        v for k, v in counters.items() if k.startswith("rejected.")) == 2
    assert counters["slots.missing"] == len(MISSING) + 2 and counters["poses.invalid"] == 1  # never arrived +
    # rejected payloads; the OOD-flagged pose
    assert recorded_tracks(tmp_path / "s.mcap", 25.0, 1.0, humans=("h1",)).tracks == {}


def test_tau_is_the_conformal_quantile_of_the_all_valid_windows(tmp_path: Path) -> None:
    joints, covs = write_session(tmp_path / "s.mcap")
    slu = build_slu_scorer()
    thr = calibrate_from_recordings([tmp_path / "s.mcap"], slu, basis_id(DEFAULT_BASIS_PATH), MotionSettings(),
                                    stride=5)
    # windows end at 50, 55, ..., 300; a window is kept when none of its 50 slots is missing or invalid
    bad = [*MISSING, OOD, MALFORMED, WRONG_HUMAN]
    ends = [e for e in range(50, 301, 5) if not any(e - 50 <= b < e for b in bad)]
    assert ends == [50, 55, 60, *range(185, 301, 5)] and thr.n_cal == len(ends)
    scores = window_scores([joints[e - 50:e] for e in ends], [covs[e - 50:e] for e in ends], slu)
    assert thr.tau == pytest.approx(conformal_quantile(scores, 0.05)) and thr.scorer_id == basis_id(DEFAULT_BASIS_PATH)
    assert thr.rank == 27 and thr.tau == scores.max() and "s.mcap" in thr.calibration  # ceil(28 x 0.95) of 27


def test_cli_writes_the_artefact_reports_a_holdout_and_refuses_a_short_session(tmp_path: Path, caplog) -> None:
    caplog.set_level(logging.INFO, logger="services.motion.recorded_calibration")
    write_session(tmp_path / "a.mcap", seed=0)
    write_session(tmp_path / "b.mcap", seed=1)
    out = tmp_path / "tau.json"
    assert main([str(tmp_path / "a.mcap"), "--out", str(out), "--holdout", str(tmp_path / "b.mcap")]) == 0
    art = json.loads(out.read_text())
    assert art["n_cal"] == 27 and art["eps_ood"] == 0.05 and np.isfinite(art["tau"])
    assert any("holdout" in r.getMessage() and "of 27 windows" in r.getMessage() for r in caplog.records)
    write_session(tmp_path / "short.mcap", n=90)  # 3 all-valid windows: no finite 95 % quantile
    assert main([str(tmp_path / "short.mcap"), "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_wilson_interval_brackets_the_rate() -> None:
    lo, hi = exceedance_interval(20, 400)
    assert lo < 0.05 < hi and hi - lo < 0.05
    assert exceedance_interval(0, 0) == (0.0, 1.0)


def test_ticks_follow_the_service_rule_not_a_fixed_grid() -> None:
    """A camera at 24.9 Hz with jitter opens no gap (a grid from the first stamp would skip a slot every
    ~10 s); a pose within half a period of the last is late; 3 lost frames leave 3 missing slots; an hour's
    gap counts as MAX_CATCH_UP_TICKS, as the service's gap ticks."""
    from services.motion.recorded_calibration import tick_slots
    from services.motion.service import MAX_CATCH_UP_TICKS

    rng = np.random.default_rng(0)
    stamps = np.arange(1000) / 24.9 + rng.uniform(-0.006, 0.006, 1000)
    slots, late = tick_slots(np.sort(stamps), 25.0)
    assert not late.any() and slots.tolist() == list(range(1000))
    s = np.array([0.0, 0.04, 0.041, 0.08, 0.24, 3600.0])
    slots, late = tick_slots(s, 25.0)
    assert late.tolist() == [False, False, True, False, False, False]
    assert slots[[0, 1, 3, 4]].tolist() == [0, 1, 2, 6] and slots[5] == 6 + MAX_CATCH_UP_TICKS
