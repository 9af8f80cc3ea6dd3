"""deploy/gen_credentials.py: a dictionary zenoh can read, private files, stable unless forced."""
from __future__ import annotations

import stat
from pathlib import Path

import pytest

from deploy.gen_credentials import read_dictionary, write_credentials


def test_dictionary_and_env_files(tmp_path: Path) -> None:
    creds = write_credentials(tmp_path, ["motion", "shield"])
    assert read_dictionary(tmp_path / "credentials.txt") == creds
    assert len(set(creds.values())) == 2 and all(len(p) >= 24 and ":" not in p for p in creds.values())
    env = (tmp_path / "motion.env").read_text().splitlines()
    assert env == ["HRC_ZENOH_USER=motion", f"HRC_ZENOH_PASSWORD={creds['motion']}"]
    for f in tmp_path.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f


def test_rerun_keeps_passwords_unless_forced(tmp_path: Path) -> None:
    first = write_credentials(tmp_path, ["motion"])
    again = write_credentials(tmp_path, ["motion", "viewer"])
    assert again["motion"] == first["motion"] and "viewer" in again
    forced = write_credentials(tmp_path, ["motion"], force=True)
    assert forced["motion"] != first["motion"]


@pytest.mark.parametrize("bad", ["a b", "a:b", ""])
def test_bad_user_names_are_refused(tmp_path: Path, bad: str) -> None:
    with pytest.raises(ValueError):
        write_credentials(tmp_path, [bad])


def test_malformed_dictionary_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "credentials.txt").write_text("motion\n")
    with pytest.raises(ValueError, match="user:password"):
        read_dictionary(tmp_path / "credentials.txt")
