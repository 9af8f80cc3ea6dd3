"""Raw wire recording: every Zenoh sample under ``hrc/**`` into MCAP, byte for byte (msgpack).

Why raw and not the scene: a raw recording can be re-decoded by shared.codec, replayed onto Zenoh
into the real shield, or re-rendered by the viewer; the scene can always be rebuilt from it. One MCAP
channel per key (topic = the key), message encoding ``msgpack``, schema name = the wire message type
(schema data empty: the contract is docs/wire.md). ``log_time`` = arrival, ``publish_time`` = the
capture stamp when the message has one."""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import msgpack
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from services.viewer.viewer import type_of_key
from shared.codec import decode
from shared.errors import WireError
from shared.messages import WireModel

log = logging.getLogger(__name__)
PROFILE = "hrc"
ENCODING = "msgpack"


@dataclass(frozen=True)
class Recorded:
    key: str
    log_time_ns: int
    payload: bytes
    type_name: str


def _capture_ns(payload: bytes) -> int:
    """The message's ``stamp`` (ns) without validating it (the recorder records, it does not judge)."""
    try:
        m = msgpack.unpackb(payload, raw=False)
        t = m.get("stamp") if isinstance(m, dict) else None
        return int(t * 1e9) if isinstance(t, (int, float)) else 0
    except Exception:  # not msgpack: still recorded, without a capture time
        return 0


class WireFile:
    """An MCAP file of raw wire messages: one channel per key, payloads as received (no validation)."""

    def __init__(self, out: str | Path, library: str = "hrc viewer") -> None:
        self.path = Path(out)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO = open(self.path, "wb")
        self._w = Writer(self._f)
        self._w.start(profile=PROFILE, library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.count = 0

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            cls = type_of_key(key)
            name = cls.__name__ if cls is not None else "unknown"
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self._w.register_schema(name=name, encoding="", data=b"")
            ch = self._channels[key] = self._w.register_channel(topic=key, message_encoding=ENCODING, schema_id=sid)
        return ch

    def add(self, key: str, payload: bytes, log_time_ns: int) -> None:
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        self._w.add_message(channel_id=self._channel(key), log_time=log_time_ns, data=payload,
                            publish_time=_capture_ns(payload) or log_time_ns, sequence=seq)
        self.count += 1

    @property
    def n_keys(self) -> int:
        return len(self._channels)

    def close(self) -> None:
        self._w.finish()
        self._f.close()


class WireRecorder:
    """Subscribes to ``pattern`` and writes samples from a writer thread (none in the Zenoh callback)."""

    def __init__(self, session: zenoh.Session, out: str | Path, pattern: str = "hrc/**") -> None:
        self.file = WireFile(out)
        self.path = self.file.path
        self._q: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._thread.start()
        self._sub = session.declare_subscriber(pattern, self._on)

    @property
    def count(self) -> int:
        return self.file.count

    def _on(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _drain(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            self.file.add(*item)

    def close(self) -> None:
        self._sub.undeclare()
        self._q.put(None)
        self._thread.join(10.0)
        self.file.close()
        log.info("recorded %d messages on %d keys to %s", self.count, self.file.n_keys, self.path)


def read(path: str | Path) -> Iterator[Recorded]:
    """Messages of a raw recording in log-time order."""
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            yield Recorded(channel.topic, message.log_time, message.data, schema.name if schema else "unknown")


def decoded(path: str | Path) -> Iterator[tuple[Recorded, WireModel | None, str]]:
    """Each recorded message decoded by its key's type: (record, message or None, rejection reason)."""
    for r in read(path):
        cls = type_of_key(r.key)
        if cls is None:
            yield r, None, "unknown_key"
            continue
        try:
            yield r, decode(cls, r.payload), ""
        except WireError as exc:
            yield r, None, exc.reason
