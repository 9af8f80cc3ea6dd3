"""Whether a camera image could show a person at all: why no detection in a view is not an empty cell.

Why: the shield runs the robot at full speed in a cell pose2d's roster calls empty (``cell_empty``). A
covered lens, a dark room, glare or a driver that hands out its last buffer again also give no new
detection, and would vouch for a clear cell while someone stands in it. A view that fails a check is
blind for that capture: its detections are not used (a frozen image shows the past, and pairing it with
the other view's present would triangulate a person where they no longer are) and the roster names it
(``Roster.blind_views``), so the shield stops (reason ``blind_view``). People the other view still sees are
then one-view people: the tracker keeps their ids on their rays, or the single-view guard starts one.

Two checks per view and capture, both cheap (~0.3 ms at 640x480):
- ``low_contrast``: the standard deviation of the grey image averaged down to a
  :data:`THUMBNAIL` grid is below ``min_contrast`` (grey levels). Averaging removes sensor noise and
  keeps the scene's structure: at 640x480 a dark frame of noise scores ~0.5, uniform noise ("snow") ~1.5,
  the simulated cell's bare floor ~4.1 (the least structured scene we ship), a lit workcell far more.
- ``frozen``: the image is identical, byte for byte, to the camera's previous ``frozen_frames - 1``
  images. A real sensor's noise makes two raw captures differ; identical ones are a stuck pipeline. Frames
  whose source is ``simulated`` are exempt: the renderer draws noise-free, so a static simulated scene
  repeats itself legitimately.

A third check needs a reference image of each camera (the empty cell in working light, taken at
commissioning; off without one):
- ``occluded``: a part of the view is covered (tape, a hand, a box in front of the lens), which the
  contrast check misses, as the rest of the image and the cover's edge keep the contrast. The image is cut
  into a :data:`BLOCKS` grid and each block's structure (the std of an 8x8-averaged grey block) is compared
  with the reference's: a block that had structure (above :data:`REFERENCE_MIN_STRUCTURE`) and now keeps
  less than :data:`LOST_RATIO` of it is lost. More than ``max_occluded`` of the structured blocks lost is
  ``occluded``. Dimmer light scales structure down uniformly (half the light keeps half of it), people in
  front of the floor add structure; a uniform cover removes it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

THUMBNAIL = (20, 15)  # (width, height) of the averaged grey image the contrast is measured on
BLOCKS = (20, 15)  # (columns, rows) of the occlusion grid; each block is 8x8 pixels of a 160x120 grey image
REFERENCE_MIN_STRUCTURE = 2.0  # grey levels: a reference block with less has nothing to lose
LOST_RATIO = 0.25  # a block keeping less than this share of its reference structure is lost
SIMULATED_SOURCE = "simulated"
log = logging.getLogger("view_health")


@dataclass
class _ViewState:
    last: np.ndarray | None = None
    repeats: int = 0  # consecutive images equal to their predecessor


@dataclass
class ViewHealth:
    """Per-camera checks of one view's image; ``min_contrast`` 0 or ``frozen_frames`` 0 turns a check off."""

    min_contrast: float = 2.5
    frozen_frames: int = 3
    references: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> structure() of its reference
    max_occluded: float = 0.3
    _views: dict[str, _ViewState] = field(default_factory=dict)

    def check(self, cam: str, image: np.ndarray, source: str = "") -> str:
        """'' when the image can show a person, else why not (``low_contrast``, ``frozen``, ``occluded``)."""
        st = self._views.setdefault(cam, _ViewState())
        same = st.last is not None and st.last.shape == image.shape and np.array_equal(st.last, image)
        st.repeats = st.repeats + 1 if same else 0
        st.last = image
        if self.frozen_frames and source != SIMULATED_SOURCE and st.repeats >= self.frozen_frames - 1:
            return "frozen"
        grey = _grey(image)  # once for both checks
        if self.min_contrast and contrast(grey) < self.min_contrast:
            return "low_contrast"
        ref = self.references.get(cam)
        if ref is not None and occluded_share(grey, ref) > self.max_occluded:
            return "occluded"
        return ""


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def contrast(image: np.ndarray) -> float:
    """Grey-level standard deviation of the image (BGR or grey) averaged down to :data:`THUMBNAIL`
    (structure, not noise)."""
    grey = _grey(image)
    return float(cv2.resize(grey, THUMBNAIL, interpolation=cv2.INTER_AREA).std())


def structure(image: np.ndarray) -> np.ndarray:
    """[rows, cols] of :data:`BLOCKS`: the grey-level std inside each block of the 160x120 average of the image
    (BGR or grey)."""
    grey = _grey(image)
    cols, rows = BLOCKS
    small = cv2.resize(grey, (8 * cols, 8 * rows), interpolation=cv2.INTER_AREA).astype(np.float32)
    return small.reshape(rows, 8, cols, 8).std(axis=(1, 3))


def occluded_share(image: np.ndarray, reference: np.ndarray) -> float:
    """Share of the reference's structured blocks that lost their structure in ``image`` (``reference`` is
    :func:`structure` of the reference image)."""
    had = reference > REFERENCE_MIN_STRUCTURE
    if not had.any():
        return 0.0
    lost = had & (structure(image) < LOST_RATIO * reference)
    return float(lost.sum() / had.sum())


def load_references(directory: str, cams: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """:func:`structure` of ``<directory>/<cam>.png`` for each camera; ValueError when one is missing,
    unreadable, of another size than the camera's calibrated (width, height), or without structure to
    compare against (a reference that cannot tell a covered lens)."""
    from pathlib import Path

    out = {}
    for cam, size in cams.items():
        path = Path(directory) / f"{cam}.png"
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"view reference {path}: missing or not an image (save a frame of camera {cam} "
                             "with python -m services.pose2d.view_health --save-frames DIR)")
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise ValueError(f"view reference {path} is {img.shape[1]}x{img.shape[0]}, camera {cam} is "
                             f"calibrated for {size[0]}x{size[1]}")
        ref = structure(img)
        if not (ref > REFERENCE_MIN_STRUCTURE).any():
            raise ValueError(f"view reference {path} has no structure to compare against: is the lens covered?")
        out[cam] = ref
    return out


def save_frames(out_dir: str, zenoh_args: list[str], timeout_s: float = 10.0) -> list[str]:
    """Write the first frame of every camera on ``hrc/camera/*/frame`` as ``<out_dir>/<cam>.png`` (the
    reference images, at the cameras' own resolution); cameras seen within ``timeout_s``."""
    import threading
    import time
    from pathlib import Path

    from services.pose2d.image_loop import frame_image
    from shared import keys
    from shared.codec import decode
    from shared.messages import Frame
    from shared.zenoh_session import ZenohConfig, open_session

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    got: dict[str, np.ndarray] = {}
    lock = threading.Lock()

    def on_frame(sample) -> None:  # type: ignore[no-untyped-def]
        frame = decode(Frame, sample.payload.to_bytes())
        with lock:
            if frame.cam not in got:
                got[frame.cam] = frame_image(frame)

    session = open_session(ZenohConfig(connect=zenoh_args) if zenoh_args else ZenohConfig())
    try:
        sub = session.declare_subscriber(keys.ALL_FRAMES, on_frame)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            time.sleep(0.1)
        sub.undeclare()
    finally:
        session.close()
    with lock:
        for cam, img in sorted(got.items()):
            cv2.imwrite(str(Path(out_dir) / f"{cam}.png"), img)
            log.info("wrote %s/%s.png (%dx%d)", out_dir, cam, img.shape[1], img.shape[0])
        return sorted(got)


def main(argv: list[str] | None = None) -> int:
    """``python -m services.pose2d.view_health IMAGE... [--reference REF.png]``: each image's contrast (and,
    against a reference, its occluded share) beside the thresholds, so an integrator can check
    ``view_min_contrast`` / ``view_max_occluded`` on frames of their own cell in its dimmest working light;
    exit status 1 when any image would be blind. ``--save-frames DIR`` writes one frame per camera from the
    wire as ``DIR/<cam>.png``: the reference images pose2d's ``view_reference_dir`` reads."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("images", nargs="*", help="image files (any format OpenCV reads)")
    ap.add_argument("--min-contrast", type=float, default=ViewHealth.min_contrast,
                    help="pose2d's view_min_contrast (default %(default)s)")
    ap.add_argument("--reference", default="", help="reference image of the same camera (the empty cell)")
    ap.add_argument("--max-occluded", type=float, default=ViewHealth.max_occluded,
                    help="pose2d's view_max_occluded (default %(default)s)")
    ap.add_argument("--save-frames", default="", metavar="DIR", help="save one frame per camera from the wire")
    ap.add_argument("--zenoh-connect", nargs="*", default=[], help="router endpoints (default: the project's)")
    ap.add_argument("--timeout-s", type=float, default=10.0, help="how long --save-frames listens")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.save_frames:
        return 0 if save_frames(args.save_frames, args.zenoh_connect, args.timeout_s) else 1
    if not args.images:
        ap.error("give image files, or --save-frames DIR")
    ref = None
    if args.reference:
        ref_img = cv2.imread(args.reference, cv2.IMREAD_COLOR)
        if ref_img is None:
            ap.error(f"{args.reference}: not an image OpenCV can read")
        ref = structure(ref_img)
    blind = 0
    for path in args.images:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            ap.error(f"{path}: not an image OpenCV can read")
        c = contrast(img)
        ok = c >= args.min_contrast
        occ = ""
        if ref is not None:
            share = occluded_share(img, ref)
            ok = ok and share <= args.max_occluded
            occ = f", occluded {share:.2f} of the reference's structure (at most {args.max_occluded:g})"
        blind += not ok
        log.log(logging.INFO if ok else logging.WARNING, "%s: contrast %.2f (at least %g)%s: %s (%dx%d)", path, c,
                args.min_contrast, occ, "sees" if ok else "BLIND", img.shape[1], img.shape[0])
    return 1 if blind else 0


if __name__ == "__main__":
    raise SystemExit(main())
