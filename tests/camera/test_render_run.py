"""The run renderer's composite, from messages alone (no Zenoh), and its bad-message accounting."""
from __future__ import annotations

import time

import numpy as np

from services.camera.render import CellRenderer, encode_jpeg
from services.camera.rig import calibration, sim_rig
from services.camera.simulation import build_scene
from services.camera.simulation.truth import sim_truth
from shared import keys
from shared.body import PART_JOINTS, PART_NAMES, part_radii
from shared.codec import encode
from shared.messages import Frame, Occupancy, Pose3D, ShieldStatus
from tools.render_run import PANEL, POSE_COL, SIDE, STATE_COL, TOP, VIEW, Collector, Snapshot, render_composite

NOW = time.time()


def messages() -> Snapshot:
    cams = sim_rig(["cam0", "cam1"])
    joints = build_scene("approach_reach", seed=0).poses_at(2.0)["h0"]
    frames = {c.cam: Frame(seq=3, stamp=NOW, cam=c.cam, width=640, height=480, encoding="jpeg",
                           data=encode_jpeg(CellRenderer(c).render([joints]), 80)) for c in cams}
    truth = sim_truth("h0", "approach_reach", joints, cams, 3, NOW)
    pose = Pose3D(seq=3, stamp=NOW, human="h0", joints=joints + 0.02, covs=np.tile(1e-4 * np.eye(3), (13, 1, 1)),
                  ood=False, source="simulated")
    k = 3
    occ = Occupancy(seq=3, stamp=NOW, human="h0", mode="iso13855", model_id="cv", v_max=1.6,
                    t_offsets=np.arange(k + 1) * 0.1, centers=np.repeat(joints[None], k + 1, 0),
                    radii=np.tile(0.05 + 0.16 * np.arange(k + 1)[:, None], (1, 13)), valid=np.ones(k + 1, bool),
                    parts=PART_NAMES, part_joints=PART_JOINTS,
                    part_radii=part_radii(np.tile(0.05 + 0.16 * np.arange(k + 1)[:, None], (1, 13))))
    status = ShieldStatus(seq=1, stamp=NOW, robot="panda", state="STOP", reason="test", data_age_s=0.05,
                          min_separation_m=0.3, link_a=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.8]]),
                          link_b=np.array([[0.0, 0.0, 0.8], [0.5, 0.0, 0.8]]), link_r=np.array([0.1, 0.08]),
                          cycle_ms_p50=1.0, cycle_ms_p99=2.0, counters={})
    return Snapshot(frames=frames, truths={"h0": truth}, poses={"h0": pose}, occupancy={"h0": occ},
                    status={"panda": status}, calibration=calibration(cams))


def near(img: np.ndarray, uv: np.ndarray, color: tuple[int, int, int], r: int = 3, tol: int = 40) -> bool:
    u, v = int(round(uv[0])), int(round(uv[1]))
    patch = img[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1].astype(int)
    return bool((np.abs(patch - np.array(color)).sum(axis=2) < tol).any())


def test_composite_shows_every_stream() -> None:
    snap = messages()
    img = render_composite(snap, now=NOW + 0.05)
    assert img.shape[1] == 2 * PANEL[0] and img.shape[0] > PANEL[1] + VIEW[1]
    # pose3d keypoints projected into camera 1 (right panel), in the pose colour.
    cam1 = sim_rig(["cam0", "cam1"])[1]
    uv, _, _ = cam1.project(snap.poses["h0"].joints)
    hits = sum(near(img, uv[j] + [PANEL[0], 0], POSE_COL) for j in range(13))
    assert hits >= 11
    # The robot's vertical link seen from the top: the base at the world origin is dark/grey.
    base = TOP.px(np.zeros(3)) + [0, PANEL[1]]
    assert img[int(base[1]), int(base[0])].mean() < 200
    # Occupancy spheres: the last step's outline radius (0.53 m) around the head in the side view.
    head = snap.occupancy["h0"].centers[-1, 0]
    edge = SIDE.px(head + [0.53, 0.0, 0.0]) + [VIEW[0], PANEL[1]]
    assert near(img, edge, (40, 140, 240), r=3, tol=120)
    # Shield state line in the STOP colour.
    bar = img[PANEL[1] + VIEW[1]:]
    assert (np.abs(bar.astype(int) - np.array(STATE_COL["STOP"])).sum(axis=2) < 30).sum() > 50


def test_composite_with_streams_absent() -> None:
    empty = render_composite(Snapshot(), now=NOW)
    assert empty.shape == render_composite(messages(), now=NOW).shape  # fixed size: a steady video
    only_frames = Snapshot(frames=messages().frames)
    assert render_composite(only_frames, now=NOW).std() > 5
    bad_frame = messages().frames["cam0"].model_copy(update={"data": b"not a jpeg"})
    render_composite(Snapshot(frames={"cam0": bad_frame}), now=NOW)


def test_collector_counts_bad_messages_and_keeps_good_ones() -> None:
    col = Collector()
    snap = messages()
    col.handle(keys.camera_frame("cam0"), encode(snap.frames["cam0"]), Frame, "frames")
    col.handle(keys.pose3d("h0"), b"\x00garbage", Pose3D, "poses")
    bad_pose = encode(snap.poses["h0"]).replace(b"simulated", b"simulatex")  # still valid
    col.handle(keys.pose3d("h0"), bad_pose, Pose3D, "poses")
    nan = snap.poses["h0"].model_copy(update={"joints": np.full((13, 3), np.nan)})
    col.handle(keys.pose3d("h1"), encode(nan), Pose3D, "poses")
    s = col.snapshot()
    assert set(s.frames) == {"cam0"} and set(s.poses) == {"h0"}
    assert s.bad == {"poses.malformed": 1, "poses.nonfinite": 1}
    render_composite(s, now=NOW)


def test_record_over_a_router_writes_video_and_png(client_factory, tmp_path) -> None:
    """Only camera frames and a garbage pose3d flow: the video is still written, the bad one counted."""
    import threading

    import cv2

    from tools.render_run import record

    pub_s, rec_s = client_factory(), client_factory()
    snap = messages()
    stop = threading.Event()

    def publish() -> None:
        pubs = {c: pub_s.declare_publisher(keys.camera_frame(c)) for c in snap.frames}
        bad = pub_s.declare_publisher(keys.pose3d("h0"))
        seq = 0
        while not stop.wait(0.04):
            seq += 1
            for c, f in snap.frames.items():
                pubs[c].put(encode(f.model_copy(update={"seq": seq, "stamp": time.time()})))
            bad.put(b"\x93garbage")

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    out = tmp_path / "run.mp4"
    try:
        stats = record(rec_s, 1.6, out, 10.0)
    finally:
        stop.set()
        th.join(2)
    assert stats["video_frames"] >= 14 and stats["received.frames"] > 10
    assert stats.get("bad.poses.malformed", 0) > 5
    cap = cv2.VideoCapture(str(out))
    ok, first = cap.read()
    n = 1 + sum(1 for _ in iter(lambda: cap.read()[0], False))
    cap.release()
    assert ok and first.shape[1] == 2 * PANEL[0] and n == stats["video_frames"]
    png = cv2.imread(str(out.with_suffix(".png")))
    assert png is not None and png.shape == first.shape


def test_plan_views_are_drawn_in_the_robot_base_frame() -> None:
    """The same cell moved in the world by the robot base pose draws the same plan views (titles aside)."""
    from shared.base_pose import parse_base_pose
    from tools.render_run import plan_views

    base = parse_base_pose("1.0 0.5 0 0 0 1.57")
    snap = messages()
    w = base.to_world
    moved = Snapshot(
        truths={h: t.model_copy(update={"joints": w(t.joints)}) for h, t in snap.truths.items()},
        poses={h: p.model_copy(update={"joints": w(p.joints)}) for h, p in snap.poses.items()},
        occupancy={h: o.model_copy(update={"centers": w(o.centers)}) for h, o in snap.occupancy.items()},
        status={r: s.model_copy(update={"link_a": w(s.link_a), "link_b": w(s.link_b)}) for r, s in snap.status.items()})
    plain = Snapshot(truths=snap.truths, poses=snap.poses, occupancy=snap.occupancy, status=snap.status)
    below_titles = slice(PANEL[1] + 30, PANEL[1] + VIEW[1])
    ref = render_composite(plain, now=NOW)[below_titles]
    assert np.abs(render_composite(moved, now=NOW, views=plan_views(base))[below_titles].astype(int) - ref).max() <= 1
    assert np.abs(render_composite(moved, now=NOW)[below_titles].astype(int) - ref).mean() > 1  # world axes differ
