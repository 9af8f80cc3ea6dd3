"""Identity of artefacts (models, calibrations, bases): content hashes that tie them together."""
from __future__ import annotations

import hashlib
from pathlib import Path


def basis_tau_path(basis: str | Path) -> Path:
    """The OOD threshold artefact of an SLU basis, ``<basis stem>_tau.json`` beside it (SLU_mot and SLU_2D)."""
    basis = Path(basis)
    return basis.with_name(basis.stem + "_tau.json")


def chain_tau_path(basis: str | Path) -> Path:
    """The simulated-chain tau of an SLU_mot basis, ``<basis stem>_tau_simchain.json`` beside it (written by
    services/motion/chain_calibration.py; torch-free, so the launcher can pair them)."""
    basis = Path(basis)
    return basis.with_name(basis.stem + "_tau_simchain.json")


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(manifest: Path) -> dict[str, str]:
    """``sha256sum``-format file -> {file name: hex digest}; empty when the file is absent."""
    entries: dict[str, str] = {}
    if manifest.is_file():
        for line in manifest.read_text().splitlines():
            digest, name = line.split(maxsplit=1)
            entries[name.strip()] = digest
    return entries


def update_manifest(paths: list[Path], manifest_name: str = "SHA256SUMS") -> Path:
    """Record the current sha256 of ``paths`` in the ``SHA256SUMS`` beside them (sorted by name);
    every tool that writes into models/ calls this, so the manifest never goes stale."""
    if not paths:
        raise ValueError("no paths")
    folder = Path(paths[0]).parent
    manifest = folder / manifest_name
    entries = read_manifest(manifest)
    for p in map(Path, paths):
        if p.parent != folder:
            raise ValueError(f"{p} is not in {folder}")
        entries[p.name] = file_sha256(p)
    manifest.write_text("".join(f"{d}  {n}\n" for n, d in sorted(entries.items())))
    return manifest
