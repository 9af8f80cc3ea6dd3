"""update_manifest keeps SHA256SUMS in step with the files a tool (re)writes."""
from __future__ import annotations

import hashlib

import pytest

from shared.artefacts import update_manifest


def test_update_manifest_adds_and_refreshes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    a, b = tmp_path / "b.json", tmp_path / "a.pt"
    a.write_text("1")
    b.write_bytes(b"2")
    update_manifest([a])
    update_manifest([b])
    a.write_text("changed")
    update_manifest([a])
    lines = (tmp_path / "SHA256SUMS").read_text().splitlines()
    assert lines == [f"{hashlib.sha256(b'2').hexdigest()}  a.pt", f"{hashlib.sha256(b'changed').hexdigest()}  b.json"]
    with pytest.raises(ValueError):
        other = tmp_path / "sub"
        other.mkdir()
        (other / "c").write_text("x")
        update_manifest([a, other / "c"])
