"""Wire messages -> Foxglove messages (pure functions: no Zenoh, no server; tests call them directly).

What a person sees: each camera image with the 3D pose projected into it (OpenCV, with the
calibration's distortion), the 3D skeleton, the occupancy sphere sets per step and the body-part
capsules, the robot's capsules coloured by the shield state. Foxglove has no capsule primitive: a
capsule is drawn as a cylinder plus a sphere at each end. Entities carry a lifetime, so a stream
that stops vanishes from the view instead of freezing (a stale view must not look valid)."""
from __future__ import annotations

import cv2
import numpy as np
from foxglove.messages import (
    Color,
    CompressedImage,
    CylinderPrimitive,
    Duration,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from shared.body import PART_JOINTS
from shared.messages import CameraModel, Frame, Occupancy, Pose3D, ShieldStatus

WORLD = "world"
STATE_COLOR = {"CONTINUE": (0.1, 0.8, 0.2), "SLOW": (1.0, 0.8, 0.0), "STOP": (0.9, 0.1, 0.1)}
VALID_RGB, OOD_RGB = (0.2, 0.6, 1.0), (1.0, 0.5, 0.0)
BONES = [(int(a), int(b)) for a, b in PART_JOINTS if a != b]  # body-part segments double as bones
IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def stamp(t: float) -> Timestamp:
    return Timestamp.from_epoch_secs(t)


def color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def point(p: np.ndarray) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def vec(p: np.ndarray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def lifetime(s: float) -> Duration:
    return Duration(sec=int(s), nsec=int(round((s - int(s)) * 1e9)))


def z_to(d: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) rotating +z onto direction ``d`` (shortest arc)."""
    n = float(np.linalg.norm(d))
    if n < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    u = d / n
    if u[2] < -1.0 + 1e-9:  # opposite: any half turn about an axis normal to z
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = np.array([-u[1], u[0], 0.0, 1.0 + u[2]])  # axis z x u, angle via the half-way vector
    return q / np.linalg.norm(q)


def sphere(center: np.ndarray, radius: float, rgba: Color) -> SpherePrimitive:
    d = 2.0 * float(radius)
    return SpherePrimitive(pose=Pose(position=vec(center), orientation=IDENTITY), size=Vector3(x=d, y=d, z=d),
                           color=rgba)


def capsule(a: np.ndarray, b: np.ndarray, radius: float, rgba: Color) -> tuple[list[SpherePrimitive], list[CylinderPrimitive]]:
    """A capsule as two end spheres and (for a non-degenerate segment) a cylinder between them."""
    spheres = [sphere(a, radius, rgba)]
    cyls: list[CylinderPrimitive] = []
    length = float(np.linalg.norm(b - a))
    if length > 1e-9:
        spheres.append(sphere(b, radius, rgba))
        q = z_to(b - a)
        d = 2.0 * float(radius)
        cyls.append(CylinderPrimitive(
            pose=Pose(position=vec(0.5 * (a + b)), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])),
            size=Vector3(x=d, y=d, z=length), bottom_scale=1.0, top_scale=1.0, color=rgba))
    return spheres, cyls


def image(frame: Frame) -> CompressedImage:
    """The camera frame as a compressed image (raw bgr8 frames are JPEG-encoded here)."""
    if frame.encoding == "jpeg":
        data, fmt = frame.data, "jpeg"
    else:
        arr = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3)
        ok, buf = cv2.imencode(".jpg", arr)
        if not ok:
            raise ValueError("JPEG encoding failed")
        data, fmt = buf.tobytes(), "jpeg"
    return CompressedImage(timestamp=stamp(frame.stamp), frame_id=frame.cam, data=data, format=fmt)


def project(cam: CameraModel, joints: np.ndarray) -> np.ndarray:
    """World joints -> pixels of ``cam`` (OpenCV projectPoints, distortion included); NaN behind it."""
    rvec, _ = cv2.Rodrigues(cam.R)
    px, _ = cv2.projectPoints(joints.astype(np.float64), rvec, cam.t.astype(np.float64), cam.K, cam.dist)
    px = px.reshape(-1, 2)
    behind = (joints @ cam.R.T + cam.t)[:, 2] <= 0
    px[behind] = np.nan
    return px


def keypoints(poses: list[Pose3D], cam: CameraModel) -> ImageAnnotations:
    """The 3D poses projected into ``cam``: joints as points, bones as a line list."""
    pts: list[PointsAnnotation] = []
    t = max((p.stamp for p in poses), default=0.0)
    for p in poses:
        if p.joints is None:
            continue
        rgb = OOD_RGB if p.ood else VALID_RGB
        px = project(cam, p.joints)
        ok = np.isfinite(px).all(axis=1)
        joint_pts = [Point2(x=float(u), y=float(v)) for (u, v), k in zip(px, ok) if k]
        pts.append(PointsAnnotation(timestamp=stamp(p.stamp), type=PointsAnnotationType.Points, points=joint_pts,
                                    outline_color=color(rgb), fill_color=color(rgb), thickness=6.0))
        seg = [Point2(x=float(px[i][0]), y=float(px[i][1])) for a, b in BONES if ok[a] and ok[b] for i in (a, b)]
        pts.append(PointsAnnotation(timestamp=stamp(p.stamp), type=PointsAnnotationType.LineList, points=seg,
                                    outline_color=color(rgb), thickness=2.0))
    return ImageAnnotations(timestamp=stamp(t), points=pts)


def skeleton(p: Pose3D, life_s: float) -> SceneEntity:
    """The triangulated skeleton (joint spheres + bones); OOD poses orange, none drawn when missing."""
    rgb = OOD_RGB if p.ood else VALID_RGB
    spheres, lines = [], []
    if p.joints is not None:
        spheres = [sphere(j, 0.03, color(rgb)) for j in p.joints]
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.02, color=color(rgb),
                               points=[point(p.joints[i]) for a, b in BONES for i in (a, b)])]
    return SceneEntity(timestamp=stamp(p.stamp), frame_id=WORLD, id=f"skeleton/{p.human}", lifetime=lifetime(life_s),
                       spheres=spheres, lines=lines,
                       texts=[] if p.joints is None else [TextPrimitive(
                           pose=Pose(position=vec(p.joints[0] + np.array([0, 0, 0.3])), orientation=IDENTITY),
                           billboard=True, font_size=0.12, color=color(rgb),
                           text=f"{p.human}{' OOD ' + p.ood_reason if p.ood else ''}")])


def occupancy(o: Occupancy, life_s: float, steps: str = "all") -> list[SceneEntity]:
    """Sphere sets (one entity, fading with the step) and body-part capsules (first and last valid step)."""
    valid = np.flatnonzero(o.valid)
    rgb = OOD_RGB if (o.ood or o.fallback) else (0.6, 0.3, 0.9)
    drawn = valid if steps == "all" or valid.size <= 2 else valid[[0, -1]]
    n = max(len(o.t_offsets) - 1, 1)
    spheres = [sphere(o.centers[s, j], o.radii[s, j], color(rgb, 0.35 - 0.25 * s / n))
               for s in drawn for j in range(o.centers.shape[1])]
    sph_caps: list[SpherePrimitive] = []
    cyls: list[CylinderPrimitive] = []
    ends = valid[[0, -1]] if valid.size else valid
    for s in sorted(set(int(x) for x in ends)):
        for p, (a, b) in enumerate(o.part_joints):
            sp, cy = capsule(o.centers[s, a], o.centers[s, b], float(o.part_radii[s, p]), color(rgb, 0.15))
            sph_caps += sp
            cyls += cy
    life = lifetime(life_s)
    return [
        SceneEntity(timestamp=stamp(o.stamp), frame_id=WORLD, id=f"occupancy/{o.human}/spheres", lifetime=life,
                    spheres=spheres),
        SceneEntity(timestamp=stamp(o.stamp), frame_id=WORLD, id=f"occupancy/{o.human}/capsules", lifetime=life,
                    spheres=sph_caps, cylinders=cyls),
    ]


def robot(st: ShieldStatus, life_s: float) -> SceneEntity:
    """The robot's capsules coloured by the shield state, with the state and reason as text."""
    rgba = color(STATE_COLOR[st.state], 0.8)
    spheres: list[SpherePrimitive] = []
    cyls: list[CylinderPrimitive] = []
    for a, b, r in zip(st.link_a, st.link_b, st.link_r):
        sp, cy = capsule(a, b, float(r), rgba)
        spheres += sp
        cyls += cy
    sep = "-" if st.min_separation_m is None else f"{st.min_separation_m:.2f} m"
    top = st.link_b[:, 2].max() + 0.3 if len(st.link_b) else 1.2
    text = TextPrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=float(top)), orientation=IDENTITY),
                         billboard=True, font_size=0.15, color=rgba, text=f"{st.state} sep {sep}\n{st.reason}")
    return SceneEntity(timestamp=stamp(st.stamp), frame_id=WORLD, id=f"robot/{st.robot}", lifetime=lifetime(life_s),
                       spheres=spheres, cylinders=cyls, texts=[text])


def status_json(st: ShieldStatus) -> dict[str, object]:
    """The shield status as a plottable JSON message."""
    return {"stamp": st.stamp, "state": st.state, "state_level": {"CONTINUE": 0, "SLOW": 1, "STOP": 2}[st.state],
            "reason": st.reason, "min_separation_m": st.min_separation_m, "data_age_s": st.data_age_s,
            "cycle_ms_p99": st.cycle_ms_p99, "humans": st.humans, "flags": st.flags}
