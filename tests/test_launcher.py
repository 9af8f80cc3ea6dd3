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
