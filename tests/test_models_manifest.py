"""models/SHA256SUMS lists every shipped artefact with its current digest (the model card cites it)."""
from __future__ import annotations

from pathlib import Path

from shared.artefacts import file_sha256, read_manifest

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_sha256sums_match_every_shipped_file() -> None:
    listed = read_manifest(MODELS / "SHA256SUMS")
    shipped = {p.name for p in MODELS.iterdir() if p.suffix in (".pt", ".json")}
    assert shipped == set(listed), f"unlisted: {shipped - set(listed)}, missing: {set(listed) - shipped}"
    for name, digest in listed.items():
        assert file_sha256(MODELS / name) == digest, f"{name} changed: rerun sha256sum"
