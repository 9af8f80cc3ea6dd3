"""Real image sources: two OpenCV ``VideoCapture`` streams (device indices or video files).

Both views are ``grab()``-ed first and ``retrieve()``-d after, so they are as close in time as the
OpenCV API allows (no hardware sync); the capture stamp is taken right after the grabs.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)


class SourceError(RuntimeError):
    """A capture device or file cannot be opened."""


@dataclass(frozen=True)
class Capture:
    stamp: float  # UNIX s, right after the grabs
    images: list[np.ndarray]  # one BGR image per camera, in source order


class VideoCaptureSource:
    """``kind`` 'devices' (``specs`` are device indices) or 'files' (paths; ``loop`` rewinds at the
    end, else :attr:`exhausted` turns True and :meth:`read` returns None)."""

    def __init__(self, kind: str, specs: list[int | str], size: tuple[int, int] | None = None,
                 loop: bool = True) -> None:
        if kind not in ("devices", "files"):
            raise ValueError(f"unknown source kind {kind!r}")
        self.kind = kind
        self.loop = loop
        self.exhausted = False
        self.caps: list[cv2.VideoCapture] = []
        for spec in specs:
            cap = cv2.VideoCapture(spec)
            if not cap.isOpened():
                self.close()
                raise SourceError(f"cannot open {kind[:-1]} {spec!r} with OpenCV VideoCapture")
            if kind == "devices" and size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
            self.caps.append(cap)
        log.info("opened %s %s", kind, specs)

    def _grab_all(self) -> bool:
        return all([cap.grab() for cap in self.caps])  # list: grab every view even if one fails

    def read(self) -> Capture | None:
        """One image per source, or None (a view failed, or the files ended without ``loop``)."""
        if self.exhausted:
            return None
        ok = self._grab_all()
        if not ok and self.kind == "files":
            if not self.loop:
                self.exhausted = True
                return None
            for cap in self.caps:  # rewind together so the views stay paired frame by frame
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok = self._grab_all()
        stamp = time.time()
        if not ok:
            return None
        images = []
        for cap in self.caps:
            good, img = cap.retrieve()
            if not good or img is None:
                return None
            images.append(img)
        return Capture(stamp, images)

    def close(self) -> None:
        for cap in self.caps:
            cap.release()
        self.caps = []
