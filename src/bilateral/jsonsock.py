"""A JSON-lines control socket: the one used by `bilateral run` (for `bilateral ctl`) and by
`bilateral hil` (for fault injection).  One reply line per request line; a connection may
carry any number of requests.  Served from a daemon thread, never from a real-time one."""

from __future__ import annotations

import json
import os
import socket
import threading
from typing import Callable

from .errors import BilateralError


class SocketInUse(BilateralError):
    """Another live process already listens on the path."""


class JsonLineServer:
    def __init__(self, path: str, handler: Callable[[dict], dict], mode: int = 0o660,
                 name: str = "control"):
        self.path, self.handler = path, handler
        if os.path.exists(path):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(path)
                raise SocketInUse(f"another process is listening on {path}")
            except (ConnectionRefusedError, FileNotFoundError):
                os.unlink(path)  # left behind by a process that died
            finally:
                probe.close()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(path)
        os.chmod(path, mode)
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while self._sock is not None:
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rwb") as f:
            for line in f:
                try:
                    req = json.loads(line.decode() or "{}")
                    reply = self.handler(req) if isinstance(req, dict) else \
                        {"ok": False, "error": "bad request: expected a JSON object"}
                except ValueError as e:
                    reply = {"ok": False, "error": f"bad request: {e}"}
                try:
                    f.write((json.dumps(reply) + "\n").encode())
                    f.flush()
                except OSError:
                    return

    def close(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            s.close()
            try:
                os.unlink(self.path)
            except OSError:
                pass
