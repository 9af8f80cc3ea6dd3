"""Locating and loading the exp-map H3.6M data set (per-subject .npz, 50 fps, 99 values/row).

The directory comes from an explicit argument, else env var ``HRC_H36M_DIR``, else
``../shared/data/h36m`` relative to the repo root. Format: ../shared/data/h36m/README.md.
"""
from __future__ import annotations

import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

ENV_VAR = "HRC_H36M_DIR"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DIR = (REPO_ROOT / ".." / "shared" / "data" / "h36m").resolve()

ACTIONS: tuple[str, ...] = (
    "walking", "eating", "smoking", "discussion", "directions", "greeting", "phoning",
    "posing", "purchases", "sitting", "sittingdown", "takingphoto", "waiting",
    "walkingdog", "walkingtogether",
)
TRAIN_SUBJECTS: tuple[str, ...] = ("S1", "S6", "S7", "S8", "S9")
VALID_SUBJECTS: tuple[str, ...] = ("S11",)
TEST_SUBJECTS: tuple[str, ...] = ("S5",)
RAW_FPS = 50

HOW_TO_OBTAIN = (
    "Human3.6M (exp-map version) not found. Obtain the original 'h3.6m.zip' (Martinez et al., "
    "CVPR 2017; linked from the siMLPe and HisRepItself READMEs; research use only under the "
    "Human3.6M licence, http://vision.imar.ro/human3.6m), convert each "
    "'dataset/S*/<action>_<subaction>.txt' (99 comma-separated values per line, 50 fps) into "
    "one '<subject>.npz' per subject with float32 arrays keyed '<action>_<subaction>' "
    "(see shared/data/h36m/README.md), and point --data-dir or the env var "
    f"{ENV_VAR} at that folder."
)


class H36MDataMissingError(FileNotFoundError):
    """Raised when the data directory or a subject file is absent; message says how to get it."""


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """Return the data directory (argument > env var > default) or raise with instructions."""
    candidate = data_dir or os.environ.get(ENV_VAR) or DEFAULT_DIR
    path = Path(candidate).expanduser().resolve()
    if not path.is_dir() or not any(path.glob("S*.npz")):
        raise H36MDataMissingError(f"{HOW_TO_OBTAIN} (looked in {path})")
    return path


def data_available(data_dir: str | os.PathLike[str] | None = None) -> bool:
    """True when the data set can be found (used by tests and bench to skip cleanly)."""
    try:
        resolve_data_dir(data_dir)
    except H36MDataMissingError:
        return False
    return True


@lru_cache(maxsize=16)
def _load_subject_cached(path: str) -> dict[str, np.ndarray]:
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


def load_subject(subject: str, data_dir: str | os.PathLike[str] | None = None) -> dict[str, np.ndarray]:
    """All sequences of one subject: ``{"walking_1": float32 [frames, 99] at 50 fps, ...}``."""
    path = resolve_data_dir(data_dir) / f"{subject}.npz"
    if not path.is_file():
        raise H36MDataMissingError(f"{HOW_TO_OBTAIN} (missing {path})")
    return _load_subject_cached(str(path))


def load_raw(
    subject: str, action: str, subaction: int, data_dir: str | os.PathLike[str] | None = None
) -> np.ndarray | None:
    """Raw rows [frames, 99] (50 fps) or None when the sequence is absent from the data set."""
    return load_subject(subject, data_dir).get(f"{action}_{subaction}")


def verify_manifest(data_dir: str | os.PathLike[str] | None = None) -> list[str]:
    """Names whose array sha256 differs from MANIFEST.json (empty list = all good)."""
    root = resolve_data_dir(data_dir)
    manifest = json.loads((root / "MANIFEST.json").read_text())
    bad: list[str] = []
    for info in manifest["files"]:
        if info.get("status") != "included":
            continue
        arr = load_subject(info["subject"], root).get(info["key"])
        name = f"{info['subject']}/{info['key']}"
        if arr is None:
            bad.append(name)
            continue
        digest = hashlib.sha256(np.ascontiguousarray(arr, dtype="<f4").tobytes()).hexdigest()
        if digest != info["sha256"]:
            bad.append(name)
    return bad


def downsample(frames: np.ndarray, phase: int = 0) -> np.ndarray:
    """50 -> 25 fps: keep frames phase, phase+2, ... (phase 0 is the literature choice)."""
    return frames[phase::2]
