"""A minimal Foxglove WebSocket client (the ``websockets`` package): subscribes to every advertised
channel and keeps each message by topic, decoded (protobuf via the advertised schema, or JSON)."""
from __future__ import annotations

import base64
import json
import struct
import threading
import time
from contextlib import ExitStack
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.viewer.foxglove_decode import decode

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


class FoxgloveClient:
    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._stack = ExitStack()
                self.ws = self._stack.enter_context(connect(url, subprotocols=[SUBPROTOCOL], open_timeout=2.0,
                                                            max_size=None))
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.channels: dict[int, dict[str, Any]] = {}
        self.server_info: dict[str, Any] | None = None
        self.messages: dict[str, list[Any]] = {}
        self._sub_to_channel: dict[int, int] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for raw in self.ws:
                if isinstance(raw, str):
                    self._control(json.loads(raw))
                elif raw and raw[0] == OP_MESSAGE_DATA:
                    sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
                    self._data(sub_id, bytes(raw[13:]))
        except ConnectionClosed:
            pass

    def _control(self, msg: dict[str, Any]) -> None:
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            subs = []
            with self._lock:
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                    sub_id = len(self._sub_to_channel) + 1
                    self._sub_to_channel[sub_id] = ch["id"]
                    subs.append({"id": sub_id, "channelId": ch["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _data(self, sub_id: int, payload: bytes) -> None:
        with self._lock:
            ch = self.channels[self._sub_to_channel[sub_id]]
        if ch["encoding"] == "json":
            value: Any = json.loads(payload)
        elif ch["encoding"] == "protobuf":
            schema = ch["schema"]
            data = base64.b64decode(schema) if ch.get("schemaEncoding") == "protobuf" else schema.encode()
            value = decode(ch["schemaName"], data, payload)
        else:
            value = payload
        with self._lock:
            self.messages.setdefault(ch["topic"], []).append(value)

    def topics(self) -> set[str]:
        with self._lock:
            return {c["topic"] for c in self.channels.values()}

    def got(self, topic: str) -> list[Any]:
        with self._lock:
            return list(self.messages.get(topic, []))

    def wait(self, cond: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(0.05)
        return bool(cond())

    def close(self) -> None:
        self._stack.close()
        self._thread.join(2.0)
