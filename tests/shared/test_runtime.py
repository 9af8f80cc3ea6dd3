"""Watchdog, liveliness, reachability and config precedence."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pydantic import ValidationError

from shared.body import PART_EXTRA, part_radii, part_segments
from shared.liveliness import AliveWatcher, declare_alive
from shared.reachability import grow_radius_at, interval_cover, iso13855_radii
from shared.watchdog import Watchdog
from shared.zenoh_session import ZenohConfig


def test_watchdog_expiry():
    w = Watchdog(0.06)
    assert w.expired("a", now=0.0)
    w.feed("a", now=1.0)
    assert not w.expired("a", now=1.05) and w.expired("a", now=1.07)


def test_iso_radius_closed_form():
    t = np.arange(11) * 0.04
    r = iso13855_radii(t, np.array([0.05, 0.1]), 1.6)
    assert r.shape == (11, 2) and np.allclose(r[:, 1], 0.1 + 1.6 * t)


def test_time_continuous_extension():
    t = np.arange(4) * 0.04
    radii = np.array([[0.1], [0.2], [0.3], [0.4]])
    valid = np.array([True, True, False, True])
    # between steps 1 and 2 the set of step 1 grows at v_max
    assert np.allclose(grow_radius_at(0.05, t, radii, valid, 2.0), 0.2 + 0.01 * 2.0)
    # step 2 invalid: step 1 grows through it
    assert np.allclose(grow_radius_at(0.1, t, radii, valid, 2.0), 0.2 + 0.06 * 2.0)
    c, r = interval_cover(0.04, 0.06, t, np.zeros((4, 1, 3)), radii, valid, 2.0)
    assert np.allclose(r, 0.2 + 0.02 * 2.0)
    assert grow_radius_at(0.0, t, radii, np.zeros(4, bool), 2.0) is None


def test_body_part_capsules_contain_segment_balls():
    rng = np.random.default_rng(1)
    r = rng.uniform(0.01, 0.3, size=13)
    pr = part_radii(r)
    a, b = part_segments(rng.normal(size=(13, 3)))
    assert pr.shape == PART_EXTRA.shape and a.shape == b.shape == (len(PART_EXTRA), 3)
    from shared.body import PART_JOINTS
    assert (pr >= np.maximum(r[PART_JOINTS[:, 0]], r[PART_JOINTS[:, 1]])).all()


def test_env_then_flags(monkeypatch):
    from pydantic_settings import BaseSettings, SettingsConfigDict

    from shared.service import parse

    class Demo(BaseSettings):
        model_config = SettingsConfigDict(env_prefix="HRC_DEMO_")
        rate_hz: float = 25.0
        name: str = "x"

    monkeypatch.setenv("HRC_DEMO_RATE_HZ", "10")
    monkeypatch.setenv("HRC_DEMO_NAME", "env")
    monkeypatch.setenv("HRC_ZENOH_CONNECT", "tcp/zenoh:7447")
    s, z, _ = parse("demo", Demo, ["--name", "cli"])
    assert s.rate_hz == 10.0 and s.name == "cli" and z.connect == ["tcp/zenoh:7447"]
    with pytest.raises(ValidationError, match="lease_ms"):
        ZenohConfig(lease_ms=5)


def test_unknown_env_vars_refused_with_a_hint(monkeypatch, capsys):
    """A variable in a service's namespace that names no setting stops the start (pydantic-settings would
    ignore it, so a misspelt setting would silently run on its default); other namespaces are left alone."""
    from pydantic_settings import BaseSettings, SettingsConfigDict

    from shared.config import unknown_env_vars
    from shared.service import parse

    class Demo(BaseSettings):
        model_config = SettingsConfigDict(env_prefix="HRC_DEMO_")
        rate_hz: float = 25.0
        model_path: str = ""
        mode: str = ""

    for var in [v for v in os.environ if v.upper().startswith(("HRC_DEMO_", "HRC_ZENOH_"))]:
        monkeypatch.delenv(var)
    monkeypatch.setenv("hrc_demo_rate_hz", "10")  # known, in any case (as pydantic-settings reads it)
    monkeypatch.setenv("HRC_OTHER_THING", "1")  # another namespace: not this service's business
    assert unknown_env_vars(Demo) == []
    assert parse("demo", Demo, [])[0].rate_hz == 10.0
    monkeypatch.setenv("HRC_DEMO_RATE", "5")
    monkeypatch.setenv("HRC_DEMO_MODEL", "m.pt")  # a prefix of a setting: that setting is the hint
    monkeypatch.setenv("HRC_ZENOH_CONECT", "tcp/zenoh:7447")
    assert unknown_env_vars(Demo) == ["HRC_DEMO_MODEL (did you mean HRC_DEMO_MODEL_PATH?)",
                                      "HRC_DEMO_RATE (did you mean HRC_DEMO_RATE_HZ?)"]
    with pytest.raises(SystemExit) as exit_:
        parse("demo", Demo, [])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "HRC_DEMO_RATE (did you mean HRC_DEMO_RATE_HZ?)" in err
    assert "HRC_ZENOH_CONECT (did you mean HRC_ZENOH_CONNECT?)" in err
    assert "HRC_OTHER_THING" not in err


def test_invalid_setting_values_exit_like_a_refused_flag(monkeypatch, capsys):
    """A value a setting refuses ends the start with exit code 2 and the validator's message (a supervisor
    that restarts crashed services can tell it from a crash)."""
    from services.shield.config import ShieldSettings
    from shared.service import parse

    monkeypatch.setenv("HRC_SHIELD_ROBOT_BASE", "1 2")
    with pytest.raises(SystemExit) as exit_:
        parse("shield", ShieldSettings, [])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "invalid settings" in err and "has 2 numbers, expected 6" in err


def test_service_process_refuses_a_misspelt_setting():
    """The real shield process: a misspelt robot base pose variable ends the start with the hint, before
    any router is needed, instead of a shield that guards a robot at the default pose."""
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("HRC_SHIELD_")}
    env["HRC_SHIELD_ROBOT_BASES"] = "1 0 0 0 0 0"
    p = subprocess.run([sys.executable, "-m", "services.shield", "--zenoh-connect", "tcp/127.0.0.1:9"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "HRC_SHIELD_ROBOT_BASES (did you mean HRC_SHIELD_ROBOT_BASE?)" in p.stderr


def test_liveliness_drop_seen(client_factory):
    a, b = client_factory(), client_factory()
    w = AliveWatcher(b)
    tok = declare_alive(a, "motion", "t1")
    deadline = time.time() + 3
    while "motion/t1" not in w.alive() and time.time() < deadline:
        time.sleep(0.01)
    assert w.service_alive("motion")
    tok.undeclare()
    deadline = time.time() + 3
    while w.service_alive("motion") and time.time() < deadline:
        time.sleep(0.01)
    assert not w.service_alive("motion")
