"""Key helpers and how the wildcards of the contract select keys."""
from __future__ import annotations

import pytest
import zenoh

from shared import keys


def test_key_layout():
    assert keys.occupancy("h0") == "hrc/occupancy/h0"
    assert keys.pose3d("h1") == "hrc/pose/h1/pose3d"
    assert keys.shield_command("panda") == "hrc/shield/panda/command"
    assert keys.alive("motion", "host-12") == "hrc/alive/motion/host-12"
    assert keys.chunk(keys.occupancy("h7"), 2) == "h7"


@pytest.mark.parametrize("bad", ["a/b", "*", "h$", "@v2", "", "h0\n", "\nh0"])
def test_bad_ids_rejected(bad):
    with pytest.raises(ValueError):
        keys.occupancy(bad)


def test_occupancy_wildcard_excludes_camera_and_pose():
    occ = zenoh.KeyExpr(keys.ALL_OCCUPANCY)
    assert occ.intersects(zenoh.KeyExpr(keys.occupancy("h0")))
    assert not occ.intersects(zenoh.KeyExpr(keys.camera_frame("left")))
    assert not occ.intersects(zenoh.KeyExpr(keys.pose3d("h0")))
    assert zenoh.KeyExpr(keys.ALL_POSE3D).intersects(zenoh.KeyExpr(keys.pose3d("h3")))
