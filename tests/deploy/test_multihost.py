"""The real pipeline on three hosts (Linux network namespaces, root): router on ``r``, camera +
pose2d on ``a``, motion + shield + an executor probe on ``b``. Cut a's cable, kill host a, restart
the router: each time the executor must be stopped within the shield's bound and allowed to move
again soon after the fault is gone, with nothing done by hand (a supervisor restarts dead processes,
as compose does). Skipped, with the reason, where namespaces cannot be created."""
from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from bench.bench_faults import CLEAR_CELL_ENV  # cell the person never nears: every STOP is a fault's
from deploy.netns import Lab, unavailable_reason
from deploy.pipeline import Deployment
from deploy.probe import first_moving, first_stop, timeline, with_slack
from services.shield.config import ShieldSettings

WHY_NOT = unavailable_reason()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=f"multi-host test needs network namespaces: {WHY_NOT}")

SHIELD = ShieldSettings()
# The shield's bound from a fault to STOP: its data watchdog, one cycle, and one camera period for
# the last message that was already on its way (plus scheduling slack on a loaded 2-core machine).
STOP_BOUND_S = SHIELD.watchdog_s + SHIELD.cycle_s + 0.04 + 0.03
RECOVER_BOUND_S = 2.0
HOLD_S = 0.5
GAP_TOLERANCE_S = 0.07  # command gaps up to validity + this are scheduling jitter, not a stop


@pytest.fixture(scope="module")
def dep(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    lab = Lab(["r", "a", "b"])
    with lab:
        d = Deployment(tmp_path_factory.mktemp("multihost"), lab=lab, env=CLEAR_CELL_ENV,
                       service_args={"pose2d": ["--ood-rate", "0", "--calibrate-frames", "20"]},
                       restart_delay_s=0.5)
        try:
            d.start()
            yield d
        finally:
            d.close()
    assert not [ns for ns in _netns() if ns.startswith(f"hrc{lab.tag}")], "namespaces left behind"


def _netns() -> list[str]:
    import subprocess

    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _moving_for(d: Deployment, hold_s: float, timeout_s: float) -> None:
    def ok() -> bool:
        now = time.time()
        sp = timeline(with_slack(d.select("cmd", now - hold_s - 1.0), GAP_TOLERANCE_S), end=now)
        if not sp or sp[-1].state == "STOP":
            return False
        return now - max((x.t1 for x in sp if x.state == "STOP"), default=sp[0].t0) >= hold_s

    if not d.wait_for(ok, timeout_s):
        sp = timeline(d.select("cmd", time.time() - 3.0), end=time.time())
        pytest.fail(f"executor never allowed to move for {hold_s} s; last spans {sp[-3:]}; logs in {d.log_dir}")


def _check(d: Deployment, t_fault: float, t_back: float, what: str, by_expiry: bool = False) -> None:
    """STOP: the shield's STOP command (or, when its commands cannot arrive, the executor's expiry)
    within the bound; recovery: the shield lets the robot move for HOLD_S (gaps < 100 ms are jitter)."""
    if by_expiry:
        stop = d.wait_for(lambda: first_stop(timeline(d.select("cmd", t_fault - 1.0), time.time()), t_fault), 3.0)
        t_stop, why = (stop.t0, stop.reason) if stop else (None, "")
    else:
        cmd = d.wait_for(lambda: d.select("cmd", t_fault, lambda c: c["state"] == "STOP")[:1], 3.0)
        t_stop, why = (cmd[0]["t"], cmd[0]["reason"]) if cmd else (None, "")
    assert t_stop is not None, f"{what}: no STOP; logs {d.log_dir}"
    t_rec = d.wait_for(lambda: first_moving(timeline(with_slack(d.select("cmd", t_back - 1.0), GAP_TOLERANCE_S), time.time()),
                                            t_back, HOLD_S), RECOVER_BOUND_S + HOLD_S + 1.0)
    assert t_rec is not None, f"{what}: no recovery within {RECOVER_BOUND_S + 1.0} s of {t_back:.3f}; logs {d.log_dir}"
    to_stop, to_rec = t_stop - t_fault, max(t_rec - t_back, 0.0)
    print(f"{what}: STOP after {1e3 * to_stop:.1f} ms ({why[:40]}), moving again {to_rec:.2f} s after back")
    assert to_stop <= STOP_BOUND_S, f"{what}: STOP after {to_stop:.3f} s > {STOP_BOUND_S:.3f} s"
    assert to_rec <= RECOVER_BOUND_S, f"{what}: recovery {to_rec:.2f} s > {RECOVER_BOUND_S} s"


def test_cut_link_of_the_camera_host(dep: Deployment) -> None:
    _moving_for(dep, 1.0, 40.0)
    t_f = dep.cut("a")
    time.sleep(1.5)  # longer than the 1 s lease: the router drops a's session
    t_back = dep.restore("a")
    _check(dep, t_f, t_back, "cut link a")


def test_kill_camera_host(dep: Deployment) -> None:
    _moving_for(dep, 1.0, 20.0)
    t_f = dep.kill_host("a")
    t_back = dep.wait_for(lambda: dep.alive_put("camera", t_f) and dep.alive_put("pose2d", t_f)
                          and max(dep.alive_put("camera", t_f), dep.alive_put("pose2d", t_f)), 20.0)
    assert t_back, f"camera/pose2d not restarted on host a; logs {dep.log_dir}"
    _check(dep, t_f, t_back, "kill host a")


def test_restart_router(dep: Deployment) -> None:
    _moving_for(dep, 1.0, 20.0)
    t_f = dep.kill("router")
    back = dep.wait_for(lambda: dep.select("alive", t_f + 0.05, lambda e: e["kind"] == "PUT"), 20.0)
    assert back, f"nobody reconnected to the restarted router; logs {dep.log_dir}"
    _check(dep, t_f, back[0]["t"], "restart router", by_expiry=True)
