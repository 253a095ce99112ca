"""`--foxglove`: the CU's topics served live over the Foxglove WebSocket protocol (foxglove-sdk).
A minimal WebSocket client written here (RFC 6455 over a plain socket) connects as Foxglove
would, sees the channels advertised with their schemas, subscribes and receives the messages."""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk is the optional 'live' extra: pip install -e '.[live]'")

from covert.cu.sinks import FoxgloveSink, LogRec  # noqa: E402
from link.foxglove import LOCATION_FIX_SCHEMA  # noqa: E402


class _WsClient:
    def __init__(self, port: int, subprotocol: str = "foxglove.sdk.v1"):
        self.s = socket.create_connection(("127.0.0.1", port), timeout=5)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                        f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.s.recv(1)
        assert b" 101 " in head.split(b"\r\n")[0], head

    def _read(self, n: int) -> bytes:
        b = b""
        while len(b) < n:
            chunk = self.s.recv(n - len(b))
            assert chunk, "connection closed"
            b += chunk
        return b

    def recv(self):
        """(opcode, payload) of the next frame (the server does not mask)."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", self._read(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", self._read(8))
        return b0 & 0x0F, self._read(n)

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        head = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + struct.pack(">H", len(data)))
        self.s.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def until(self, pred, timeout_s: float = 5.0):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            op, payload = self.recv()
            if pred(op, payload):
                return op, payload
        raise AssertionError("expected frame did not come")


def test_topics_are_advertised_and_delivered():
    sink = FoxgloveSink(port=0)
    try:
        fix = {"timestamp": {"sec": 1, "nsec": 2}, "frame_id": "uav3", "latitude": -35.36, "longitude": 149.16,
               "altitude": 600.0, "position_covariance": [0.0] * 9, "position_covariance_type": 0}
        sink.put(LogRec("/uav/3/fix", 1_000, fix, "foxglove.LocationFix", LOCATION_FIX_SCHEMA))
        sink.put(LogRec("/mavlink/in", 1_000, b"\xfd\x00"))  # raw topics are not served
        ws = _WsClient(sink.port)
        _, adv = ws.until(lambda op, p: op == 1 and json.loads(p).get("op") == "advertise")
        chans = {c["topic"]: c for c in json.loads(adv)["channels"]}
        assert set(chans) == {"/uav/3/fix"}
        c = chans["/uav/3/fix"]
        assert c["schemaName"] == "foxglove.LocationFix" and c["encoding"] == "json"
        assert json.loads(c["schema"]) == LOCATION_FIX_SCHEMA
        ws.send_text(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": c["id"]}]}))
        time.sleep(0.3)
        fix2 = dict(fix, latitude=-35.37)
        sink.put(LogRec("/uav/3/fix", 2_000_000_000, fix2, "foxglove.LocationFix", LOCATION_FIX_SCHEMA))
        _, msg = ws.until(lambda op, p: op == 2 and p[0] == 1)
        sub_id, t_ns = struct.unpack_from("<IQ", msg, 1)
        assert sub_id == 7 and t_ns == 2_000_000_000
        assert json.loads(msg[13:]) == fix2
        ws.s.close()
    finally:
        sink.close()


def test_a_busy_port_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        with pytest.raises(ValueError, match="cannot serve Foxglove WebSocket"):
            FoxgloveSink(port=s.getsockname()[1])
