"""The calibration queryable (``hrc/config/calibration``): every camera's K, distortion, R, t.

A queryable rather than a publication: a consumer that starts late asks and gets the answer at
once (plain subscribers get no history)."""
from __future__ import annotations

import logging

import zenoh

from shared import keys
from shared.codec import encode
from shared.messages import Calibration
from shared.metrics import Counters


def serve_calibration(session: zenoh.Session, calibration: Calibration, counters: Counters,
                      log: logging.Logger) -> zenoh.Queryable:
    payload = encode(calibration)

    def on_query(query: zenoh.Query) -> None:
        try:
            query.reply(keys.CALIBRATION, payload)
            counters.inc("calibration.replies")
        except Exception:  # a vanished querier must not take the service down
            counters.inc("calibration.reply_failed")
            log.warning("calibration reply failed", exc_info=True)

    q = session.declare_queryable(keys.CALIBRATION, on_query)
    log.info("serving calibration of %s on %s", [c.cam for c in calibration.cameras], keys.CALIBRATION)
    return q
