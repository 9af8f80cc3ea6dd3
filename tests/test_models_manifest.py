"""models/SHA256SUMS lists every shipped artefact with its current digest (the model card cites it)."""
from __future__ import annotations

import hashlib
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_sha256sums_match_every_shipped_file() -> None:
    listed = {}
    for line in (MODELS / "SHA256SUMS").read_text().splitlines():
        digest, name = line.split(maxsplit=1)
        listed[name.strip()] = digest
    shipped = {p.name for p in MODELS.iterdir() if p.suffix in (".pt", ".json")}
    assert shipped == set(listed), f"unlisted: {shipped - set(listed)}, missing: {set(listed) - shipped}"
    for name, digest in listed.items():
        assert hashlib.sha256((MODELS / name).read_bytes()).hexdigest() == digest, f"{name} changed: rerun sha256sum"
