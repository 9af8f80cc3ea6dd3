"""ISO 13855 occupancy: closed-form radii, measurement radius vs Monte Carlo, sound anchoring, the
time-continuous extension against simulated speed-bounded motion, and the Occupancy message."""
from __future__ import annotations

import numpy as np
import pytest

from services.motion.iso13855 import Iso13855Sets, measurement_radius
from services.motion.occupancy_builder import occupancy_message, predicted_sets
from shared.body import PART_EXTRA, PART_JOINTS
from shared.codec import decode, encode
from shared.messages import Occupancy
from shared.reachability import grow_radius_at

DT, KP, V = 0.04, 10, 1.6
CHI2_3_099 = 11.344866730144373  # chi-square, 3 dof, 0.99 quantile (tables)
T0 = 1.7e9


def spd(rng: np.random.Generator, scale: float = 0.01) -> np.ndarray:
    a = rng.normal(size=(13, 3, 3)) * scale
    return a @ np.swapaxes(a, -1, -2) + 1e-6 * np.eye(3)


def test_measurement_radius_closed_form_and_monte_carlo():
    covs = np.tile(np.diag([1e-4, 4e-4, 9e-4]), (13, 1, 1))
    r = measurement_radius(covs, 0.99, r_min=0.0)
    assert np.allclose(r, np.sqrt(CHI2_3_099 * 9e-4))
    # isotropic Gaussian: the ball holds exactly 99 % (binomial 5-sigma tolerance over 200k samples)
    iso = np.tile(np.eye(3) * 4e-4, (13, 1, 1))
    r_iso = measurement_radius(iso, 0.99)[0]
    x = np.random.default_rng(0).normal(scale=0.02, size=(200_000, 3))
    frac = (np.linalg.norm(x, axis=1) <= r_iso).mean()
    assert abs(frac - 0.99) < 5 * np.sqrt(0.99 * 0.01 / 200_000)
    assert measurement_radius(np.zeros((13, 3, 3)), 0.99, r_min=0.005).tolist() == [0.005] * 13


def test_iso_radii_closed_form_and_anchoring():
    rng = np.random.default_rng(1)
    pose, covs = rng.normal(size=(13, 3)), spd(rng)
    iso = Iso13855Sets(V, KP, DT, chi2_level=0.99, r_min=0.005, max_anchor_age_s=1.0)
    anchor = iso.anchor(pose, covs, T0)
    r_meas = np.maximum(np.sqrt(CHI2_3_099 * np.linalg.eigvalsh(covs)[:, -1]), 0.005)
    sets = iso.sets(T0, anchor, 13)
    assert np.allclose(sets.t_offsets, np.arange(KP + 1) * DT) and sets.valid.all()
    assert np.allclose(sets.radii, r_meas[None] + V * np.arange(KP + 1)[:, None] * DT)
    assert np.allclose(sets.centers, pose[None])
    # an OOD tick 3 frames later reuses the anchor: centres stay, radii grow by v * age
    later = iso.sets(T0 + 3 * DT, anchor, 13)
    assert np.allclose(later.centers, pose[None])
    assert np.allclose(later.radii, sets.radii + V * 3 * DT)
    # the set published later covers the earlier set at the same absolute time (never shrinks);
    # 1e-6 m: float64 UNIX stamps resolve ~0.4 us, i.e. < 1e-6 m at 1.6 m/s
    assert (later.radii[:-3] >= sets.radii[3:] - 1e-6).all()
    # too old / no anchor: invalid, never a stale valid set
    assert not iso.sets(T0 + 1.01, anchor, 13).valid.any()
    assert not iso.sets(T0, None, 13).valid.any()


def test_time_continuous_extension_covers_speed_bounded_motion():
    """Oracle: random trajectories starting within r_meas of the anchor with speed <= v_max; at random
    times (including between steps and past the horizon) the extended set must contain the joint."""
    rng = np.random.default_rng(2)
    iso = Iso13855Sets(V, KP, DT, r_min=0.01)
    covs = np.tile(np.eye(3) * 1e-4, (13, 1, 1))
    pose = rng.normal(size=(13, 3))
    age = 2 * DT  # published on an OOD tick two frames after the anchor
    sets = iso.sets(T0 + age, iso.anchor(pose, covs, T0), 13)
    for _ in range(200):
        u = rng.normal(size=3)
        start = pose[5] + (u / np.linalg.norm(u)) * rng.uniform(0, iso.anchor(pose, covs, T0).r_meas[5])
        vel_dir = rng.normal(size=3)
        speed = rng.uniform(0, V)
        t = rng.uniform(0, KP * DT + 0.2)  # offset from the published stamp
        pos = start + vel_dir / np.linalg.norm(vel_dir) * speed * (age + t)
        r = grow_radius_at(t, sets.t_offsets, sets.radii, sets.valid, V)
        assert np.linalg.norm(pos - sets.centers[0, 5]) <= r[5] + 1e-6
        # ISO sets are linear in time: the extension equals the closed form everywhere
        assert np.isclose(r[5], iso.anchor(pose, covs, T0).r_meas[5] + V * (age + t), atol=1e-6)


def test_occupancy_message_round_trip():
    rng = np.random.default_rng(3)
    iso = Iso13855Sets(V, KP, DT)
    sets = iso.sets(T0, iso.anchor(rng.normal(size=(13, 3)), spd(rng), T0), 13)
    import time
    now = time.time()
    msg = occupancy_message("h1", 7, now, sets, mode="iso13855", v_max=V, model_id="iso13855", ood=False)
    back = decode(Occupancy, encode(msg))
    assert back.epsilon is None and back.mode == "iso13855" and back.seq == 7
    assert np.allclose(back.radii, sets.radii) and back.valid.all()
    want = np.maximum(sets.radii[:, PART_JOINTS[:, 0]], sets.radii[:, PART_JOINTS[:, 1]]) + PART_EXTRA
    assert np.allclose(back.part_radii, want)
    invalid = iso.sets(now, None, 13)
    back = decode(Occupancy, encode(occupancy_message("h1", 8, now, invalid, mode="iso13855", v_max=V,
                                                       model_id="iso13855", ood=True)))
    assert not back.valid.any() and back.ood


class FakeRadii:
    """Stand-in RadiusModel: r = 2 sqrt(lambda_max) (the conformal form with alpha = 2)."""

    epsilon, calibration_id = 0.01, "cal-test"

    def radii(self, covs):
        return 2.0 * np.sqrt(np.linalg.eigvalsh(covs)[..., -1])


def test_conformal_mode_uses_m_and_falls_back_to_iso_per_step():
    rng = np.random.default_rng(4)
    iso = Iso13855Sets(V, KP, DT)
    base = iso.sets(T0, iso.anchor(rng.normal(size=(13, 3)), spd(rng), T0), 13)
    means = rng.normal(size=(KP, 13, 3))
    covs = np.stack([spd(rng) for _ in range(KP)])
    means[-3:] = np.nan  # three slots shifted out of M
    covs[-3:] = np.nan
    built = predicted_sets(base, means, covs, FakeRadii())
    assert built.fallback and built.sets.valid.all()
    assert np.allclose(built.sets.centers[1:KP - 2], means[:-3])
    assert np.allclose(built.sets.radii[1:KP - 2], 2 * np.sqrt(np.linalg.eigvalsh(covs[:-3])[..., -1]))
    assert np.allclose(built.sets.radii[KP - 2:], base.radii[KP - 2:])  # ISO steps
    assert np.allclose(built.sets.radii[0], base.radii[0])  # step 0: current measurement
    full = predicted_sets(base, np.nan_to_num(means), np.where(np.isnan(covs), 1e-4 * np.eye(3), covs), FakeRadii())
    assert not full.fallback


def test_conformal_artefact_hook():
    """The real artefact loader of services/motion/conformal.py plugs in as a RadiusModel."""
    conformal = pytest.importorskip("services.motion.conformal")
    from services.motion.occupancy_builder import ArtefactRadii

    alpha = np.linspace(1.0, 3.0, KP * 13).reshape(KP, 13)
    art = conformal.make_artefact(alpha, epsilon=0.01, calibrator="max_score", n_windows=500, n_sequences=5,
                                  dt_s=DT, data={"split": "test"}, protocol="unit-test", model_id="cv",
                                  model_sha256="0" * 64)
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        path = conformal.save_calibration(art, Path(d) / "cal.json")
        model = ArtefactRadii(str(path))
    rng = np.random.default_rng(5)
    covs = np.stack([spd(rng) for _ in range(KP)])
    assert model.calibration_id == art.id and model.epsilon == 0.01
    assert np.allclose(model.radii(covs), alpha * np.sqrt(np.linalg.eigvalsh(covs)[..., -1]))


def test_shifted_buffer_keeps_the_alpha_of_its_original_horizon():
    """After n shifts slot k of M is the (k + n)-index prediction: radius alpha[k + n] sqrt(lambda)."""

    class PerStep:
        epsilon, calibration_id = 0.01, "cal-steps"
        alpha = np.arange(1.0, KP + 1.0)[:, None] * np.ones((KP, 13))

        def radii(self, covs):
            return self.alpha * np.sqrt(np.linalg.eigvalsh(covs)[..., -1])

    rng = np.random.default_rng(6)
    iso = Iso13855Sets(V, KP, DT)
    base = iso.sets(T0, iso.anchor(rng.normal(size=(13, 3)), spd(rng), T0), 13)
    means = rng.normal(size=(KP, 13, 3))
    covs = np.stack([spd(rng) for _ in range(KP)])
    means[-2:] = np.nan
    covs[-2:] = np.nan  # two shifts
    built = predicted_sets(base, means, covs, PerStep(), m_age=2)
    lam = np.linalg.eigvalsh(covs[:-2])[..., -1]
    assert np.allclose(built.sets.radii[1:KP - 1], PerStep.alpha[2:] * np.sqrt(lam))
    assert built.fallback and np.allclose(built.sets.radii[KP - 1:], base.radii[KP - 1:])
