"""A Foxglove WebSocket client for the tests, on the ``websockets`` library (not the project's
code): the handshake, serverInfo / advertise / advertiseServices, subscribe, binary message
data, parameters and service calls, as the protocol spells them
(github.com/foxglove/ws-protocol, docs/spec.md).

The Foxglove SDK names the protocol ``foxglove.sdk.v1``; ``foxglove.websocket.v1`` is its older
name, which the SDK no longer accepts.  The client offers both and records which one the server
took.
"""

from __future__ import annotations

import json
import socket
import struct
import time
from dataclasses import dataclass

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
OP_MESSAGE_DATA = 0x01
OP_SERVICE_RESPONSE = 0x03
OP_SERVICE_REQUEST = 0x02


@dataclass
class Message:
    subscription: int
    log_time: int
    payload: bytes
    received_ns: int      # time.monotonic_ns() when it arrived


class FoxgloveClient:
    def __init__(self, url: str, max_queue: int | None = 4096, rcvbuf: int | None = None):
        sock = None
        if rcvbuf is not None:
            # a small receive buffer, set before connecting so the kernel does not grow it: a
            # client that stops reading then holds the server's data back at once
            host, port = url.removeprefix("ws://").rsplit(":", 1)
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.connect((host.strip("[]"), int(port)))
        self._connecting = connect(url, sock=sock, subprotocols=list(SUBPROTOCOLS),
                                   max_size=1 << 24, max_queue=max_queue, open_timeout=20,
                                   compression=None)
        self.ws = self._connecting.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}      # channel id -> advertised channel
        self.services: dict[str, dict] = {}      # name -> advertised service
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[Message] = []
        self.responses: dict[int, bytes] = {}    # call id -> payload
        self.json: list[dict] = []               # every other JSON op, in order
        self.closed = False                      # the server closed the connection

    def close(self) -> None:
        self._connecting.__exit__(None, None, None)

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- receiving

    def pump(self, until=lambda: False, timeout: float = 10.0) -> bool:
        """Read until ``until()`` holds (True) or ``timeout`` s pass (False)."""
        deadline = time.monotonic() + timeout
        while not until():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                m = self.ws.recv(timeout=min(left, 0.2))
            except TimeoutError:
                continue
            except ConnectionClosed:
                self.closed = True      # what came before the close has been read
                return until()
            self._take(m)
        return True

    def _take(self, m) -> None:
        if isinstance(m, str):
            j = json.loads(m)
            op = j.get("op")
            if op == "serverInfo":
                self.server_info = j
            elif op == "advertise":
                for c in j["channels"]:
                    self.channels[c["id"]] = c
            elif op == "advertiseServices":
                for s in j["services"]:
                    self.services[s["name"]] = s
            else:
                self.json.append(j)
            return
        now = time.monotonic_ns()
        if m[0] == OP_MESSAGE_DATA:
            sub, t = struct.unpack_from("<IQ", m, 1)
            self.messages.append(Message(sub, t, bytes(m[13:]), now))
        elif m[0] == OP_SERVICE_RESPONSE:
            _sid, call, n = struct.unpack_from("<III", m, 1)
            self.responses[call] = bytes(m[13 + n:])

    # -- asking

    def topic_channel(self, topic: str) -> dict:
        return next(c for c in self.channels.values() if c["topic"] == topic)

    def subscribe(self, *topics: str) -> dict[str, int]:
        """Subscribe to ``topics`` (all advertised ones when none): topic -> subscription id."""
        self.pump(lambda: self.channels, 10)
        chans = [c for c in self.channels.values() if not topics or c["topic"] in topics]
        subs = []
        for c in chans:
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = c["id"]
            subs.append({"id": sid, "channelId": c["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return {self.channels[s["channelId"]]["topic"]: s["id"] for s in subs}

    def set_parameters(self, params: dict, request_id: str | None = None) -> None:
        msg: dict = {"op": "setParameters",
                     "parameters": [{"name": k, "value": v} for k, v in params.items()]}
        if request_id is not None:
            msg["id"] = request_id
        self.ws.send(json.dumps(msg))

    def get_parameters(self, names: list[str], request_id: str) -> None:
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": names,
                                 "id": request_id}))

    def call_service(self, name: str, payload: bytes, call_id: int,
                     encoding: str = "json") -> None:
        self.pump(lambda: name in self.services, 10)
        enc = encoding.encode()
        self.ws.send(bytes([OP_SERVICE_REQUEST])
                     + struct.pack("<III", self.services[name]["id"], call_id, len(enc))
                     + enc + payload)

    def ops(self, op: str) -> list[dict]:
        return [j for j in self.json if j.get("op") == op]
