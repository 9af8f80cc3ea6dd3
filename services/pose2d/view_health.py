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
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

THUMBNAIL = (20, 15)  # (width, height) of the averaged grey image the contrast is measured on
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
    _views: dict[str, _ViewState] = field(default_factory=dict)

    def check(self, cam: str, image: np.ndarray, source: str = "") -> str:
        """'' when the image can show a person, else why not (``low_contrast`` or ``frozen``)."""
        st = self._views.setdefault(cam, _ViewState())
        same = st.last is not None and st.last.shape == image.shape and np.array_equal(st.last, image)
        st.repeats = st.repeats + 1 if same else 0
        st.last = image
        if self.frozen_frames and source != SIMULATED_SOURCE and st.repeats >= self.frozen_frames - 1:
            return "frozen"
        if self.min_contrast and contrast(image) < self.min_contrast:
            return "low_contrast"
        return ""


def contrast(image: np.ndarray) -> float:
    """Grey-level standard deviation of the image averaged down to :data:`THUMBNAIL` (structure, not noise)."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return float(cv2.resize(grey, THUMBNAIL, interpolation=cv2.INTER_AREA).std())


def main(argv: list[str] | None = None) -> int:
    """``python -m services.pose2d.view_health IMAGE...``: each image's contrast beside the threshold, so an
    integrator can check ``view_min_contrast`` on frames of their own cell in its dimmest working light.
    Exit status 1 when any image would be blind."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("images", nargs="+", help="image files (any format OpenCV reads)")
    ap.add_argument("--min-contrast", type=float, default=ViewHealth.min_contrast,
                    help="pose2d's view_min_contrast (default %(default)s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    blind = 0
    for path in args.images:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            ap.error(f"{path}: not an image OpenCV can read")
        c = contrast(img)
        ok = c >= args.min_contrast
        blind += not ok
        log.log(logging.INFO if ok else logging.WARNING, "%s: contrast %.2f (%s at %g; %dx%d)", path, c,
                "sees" if ok else "BLIND: low_contrast", args.min_contrast, img.shape[1], img.shape[0])
    return 1 if blind else 0


if __name__ == "__main__":
    raise SystemExit(main())
