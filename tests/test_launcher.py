"""Launcher: the renderer (an observer) runs at a lower CPU priority than the services."""
import os
import sys

from services.launcher import PIPELINE, Child, build_children


def test_only_the_renderer_is_niced() -> None:
    children = build_children("tcp/127.0.0.1:7447", True, "out/run.mp4", 30.0, {}, render_nice=7)
    nice = {c.name: c.nice for c in children}
    assert nice == {"router": 0, **{n: 0 for n in PIPELINE}, "render": 7}
    assert build_children("tcp/127.0.0.1:7447", True, "x.mp4", None, {}, render_nice=-5)[-1].nice == 0  # never raised


def test_a_niced_child_process_runs_at_the_added_niceness(tmp_path) -> None:
    child = Child("probe", [sys.executable, "-c", "import os; print(os.nice(0))"], nice=4)
    child.start(dict(os.environ), tmp_path)
    assert child.proc is not None and child.proc.wait(timeout=30) == 0
    assert int((tmp_path / "probe.log").read_text().split()[-1]) == min(os.nice(0) + 4, 19)


def test_simulated_pipeline_gets_the_chain_calibrated_tau() -> None:
    """Sim camera + sim 2D detector (the default): tau_mot from the chain calibration; real sensors,
    another SLU network/basis or an explicit tau: left alone."""
    from services.launcher import ROOT, simulated_chain_env

    assert simulated_chain_env({})["HRC_MOTION_SLU_TAU"] == str(ROOT / "models/slu_mot_tau_simchain.json")
    assert simulated_chain_env({"HRC_CAMERA_BACKEND": "sim", "HRC_POSE2D_BACKEND": "sim"})["HRC_MOTION_SLU_TAU"]
    for env in ({"HRC_CAMERA_BACKEND": "devices"}, {"HRC_POSE2D_BACKEND": "yolo"},
                {"HRC_MOTION_SLU_ARTEFACT": "models/no_chain_tau.pt"}, {"HRC_MOTION_SLU_MODEL": "x.pt"}):
        assert "HRC_MOTION_SLU_TAU" not in simulated_chain_env(env), env
    assert simulated_chain_env({"HRC_MOTION_SLU_TAU": "mine.json"})["HRC_MOTION_SLU_TAU"] == "mine.json"
    # a backend chosen through a child's extra flags counts as much as its env var (argparse: last wins)
    for extra in ({"pose2d": ["--backend", "yolo"]}, {"camera": ["--seed", "1", "--backend=devices"]},
                  {"pose2d": ["--backend", "sim", "--backend", "yolo"]}):
        assert "HRC_MOTION_SLU_TAU" not in simulated_chain_env({}, extra), extra
    assert "HRC_MOTION_SLU_TAU" in simulated_chain_env({"HRC_POSE2D_BACKEND": "yolo"}, {"pose2d": ["--backend", "sim"]})
    assert "HRC_MOTION_SLU_TAU" in simulated_chain_env({}, {"camera": ["--seed", "1"]})
    # another basis with its own chain tau (the optional sentinel) gets that one, not the default's
    sentinel = {"HRC_MOTION_SLU_MODEL": "models/motion_sentinel_j13.pt", "HRC_MOTION_SLU_ARTEFACT": "models/slu_sentinel.pt"}
    assert simulated_chain_env(sentinel)["HRC_MOTION_SLU_TAU"] == str(ROOT / "models/slu_sentinel_tau_simchain.json")


def test_each_chain_tau_artefact_belongs_to_its_basis() -> None:
    """The launcher's pairing (<basis stem>_tau_simchain.json) is what the service accepts: the tau's
    scorer id names that basis (a rebuilt basis without a recalibrated chain tau is refused at start),
    and the noisier chain gives the larger tau."""
    from services.launcher import ROOT, chain_tau_for
    from services.motion.slu_motion import build_slu_scorer

    for model, basis in ((None, "models/slu_mot.pt"), ("models/motion_sentinel_j13.pt", "models/slu_sentinel.pt")):
        scorer = build_slu_scorer(model and ROOT / model, ROOT / basis, chain_tau_for(basis))
        assert scorer.tau is not None and "simulated 2D stage" in scorer.tau.calibration
        assert scorer.tau.tau > build_slu_scorer(model and ROOT / model, ROOT / basis).tau.tau  # type: ignore[union-attr]


def test_one_robot_base_for_the_shield_and_the_simulated_cell() -> None:
    import pytest

    from services.launcher import robot_base_env

    spec = "1 0.5 0 0 0 1.57"
    env = robot_base_env({"PATH": "/bin"}, spec)
    assert env["HRC_SHIELD_ROBOT_BASE"] == env["HRC_CAMERA_ROBOT_BASE"] == spec and env["PATH"] == "/bin"
    assert robot_base_env({"HRC_SHIELD_ROBOT_BASE": "0 0 0 0 0 1"}, spec)["HRC_SHIELD_ROBOT_BASE"] == "0 0 0 0 0 1"
    assert robot_base_env({"A": "b"}, "") == {"A": "b"}  # no pose given: the services' own defaults
    with pytest.raises(ValueError, match="x y z roll pitch yaw"):
        robot_base_env({}, "1 2 3")


def test_a_service_that_refuses_its_configuration_ends_the_run_with_its_reason(tmp_path) -> None:
    """A refused setting (exit 2) is not restarted forever: the launcher shows the service's own error line
    and stops everything with exit code 2. Real processes: router, the services, the launcher."""
    import subprocess
    import time

    from services.launcher import ROOT

    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("HRC_")}
    env.update(HRC_MOTION_MODEL="models/motion_deployment_j13.pt", PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "services", "--duration", "60", "--render", "", "--endpoint",
                        "tcp/127.0.0.1:7461", "--log-dir", str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=90)
    assert p.returncode == 2, p.stderr[-2000:]
    assert time.monotonic() - t0 < 45.0  # stopped on the refusal, not at --duration
    assert "HRC_MOTION_MODEL (did you mean HRC_MOTION_MODEL_PATH?)" in p.stderr
    assert "motion refused its configuration" in p.stderr and "restarted motion" not in p.stderr


def test_a_dead_child_shows_only_what_it_wrote_this_run(tmp_path) -> None:
    """Logs are appended across runs: the lines shown for a child that died are its own, not the last run's."""
    (tmp_path / "probe.log").write_text("old run: all fine\n")
    child = Child("probe", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"])
    child.start(dict(os.environ), tmp_path)
    assert child.proc is not None and child.proc.wait(30) == 3
    assert child.last_lines() == ["boom"]
    silent = Child("silent", [sys.executable, "-c", "pass"])
    (tmp_path / "silent.log").write_text("old run: all fine\n")
    silent.start(dict(os.environ), tmp_path)
    assert silent.proc is not None and silent.proc.wait(30) == 0
    assert silent.last_lines() == []
