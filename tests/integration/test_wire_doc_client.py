"""The worked client of docs/wire.md, run verbatim (endpoint and wait patched), decodes occupancy
published by our own codec over a real router. Keeps the document and the code in step."""
from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from shared import keys
from shared.body import PART_JOINTS, PART_NAMES
from shared.codec import encode
from shared.messages import Occupancy
from shared.zenoh_session import safety_publisher

DOC = Path(__file__).resolve().parents[2] / "docs" / "wire.md"


def doc_client_code() -> str:
    text = DOC.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "docs/wire.md lost its worked example"
    return blocks[0]


def test_doc_client_decodes_occupancy(router_endpoint, client_factory, tmp_path):
    code = doc_client_code()
    assert "shared" not in code and "pydantic" not in code  # only zenoh + msgpack + numpy
    code = code.replace("tcp/127.0.0.1:7447", router_endpoint).replace("time.sleep(5)", "time.sleep(3)")
    script = tmp_path / "client.py"
    script.write_text(code)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    session = client_factory()
    pub = safety_publisher(session, keys.occupancy("h0"))
    s = 11
    t = np.arange(s) * 0.04
    stop = threading.Event()

    def publish():
        seq = 0
        while not stop.is_set():
            radii = np.tile(0.05 + 1.6 * t[:, None], (1, 13))
            msg = Occupancy(seq=seq, stamp=time.time(), human="h0", mode="iso13855", model_id="test", v_max=1.6,
                            t_offsets=t, centers=np.tile(np.array([1.0, 2.0, 1.7]), (s, 13, 1)), radii=radii,
                            valid=np.ones(s, bool), parts=PART_NAMES, part_joints=PART_JOINTS,
                            part_radii=radii[:, PART_JOINTS[:, 0]] + 0.1)
            pub.put(encode(msg))
            seq += 1
            time.sleep(0.04)

    th = threading.Thread(target=publish)
    th.start()
    try:
        out, _ = proc.communicate(timeout=20)
    finally:
        stop.set()
        th.join()
    lines = [ln for ln in out.splitlines() if ln.startswith("hrc/occupancy/h0")]
    assert len(lines) > 10, out
    assert "iso13855" in lines[-1] and "head now at [1.  2.  1.7]" in lines[-1] and "r=0.05 m" in lines[-1]
    assert "r=0.69 m" in lines[-1]
