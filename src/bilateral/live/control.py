"""Control from the live view (``--live-control``): the live gains as Foxglove parameters, and
an e-stop service.

The protocol has no authentication and a gain change moves motors, so this is off unless
asked for, and on an address other machines can reach only with a token
(``--live-control-token``): a client sets the parameter ``auth.token`` to it first, and only
that connection may then change gains or release the e-stop.  Engaging the e-stop needs no
token: stopping is the safe direction, and a stop must never wait for a login.

A hostile client must not be able to flood the others off: every status message goes to every
client (the protocol has no other kind), and the SDK disconnects a client whose queue fills.
So a request carries at most :data:`MAX_PARAMETERS` parameters and gets one status, statuses
are rate-limited (:data:`STATUS_RATE` a second, the rest counted and said once), and a wrong
token is written to the trace once per connection.

A gain goes exactly where `bilateral ctl set` sends it (``rt.commands``, the out-of-process
gate worker, the stability gate's refusal), on a thread of its own: the SDK's callback returns
at once with the values in force, and the outcome follows as new parameter values and a status
message.  The e-stop is answered on the SDK's service thread at once (the loop's mailbox), as
`ctl estop` is on the control socket's.

Not real-time code; nothing here runs on the loop's thread.
"""

from __future__ import annotations

import hmac
import json
import math
import threading
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any

from ..rt.commands import LIVE_KEYS
from ..rt.rate_limit import TokenBucket

if TYPE_CHECKING:
    from ..rt.supervisor import Supervisor

__all__ = ["ESTOP_SERVICE", "MIN_TOKEN_CHARS", "TOKEN_PARAMETER", "LiveControl"]

ESTOP_SERVICE = "/bilateral/estop"
TOKEN_PARAMETER = "auth.token"
MIN_TOKEN_CHARS = 16          # guessing one over the wire must stay hopeless
MAX_REQUEST_BYTES = 4096      # an e-stop request is {"engage": true}; anything longer is abuse
SET_TIMEOUT_S = 120.0         # the gate worker's own bound is tighter; this only ends the wait
MAX_PARAMETERS = 8            # per setParameters: the four gains and the token, with room
STATUS_RATE = 10.0            # statuses a second to all clients, in bursts of STATUS_BURST
STATUS_BURST = 20
MAX_TOKEN_BYTES = 1024

ESTOP_REQUEST_SCHEMA = {
    "title": "bilateral/EstopRequest",
    "description": "Engage (default) or release the e-stop, as `bilateral ctl estop "
                   "[--release]`. Releasing does not clear the latched fault: that takes a "
                   "reset.",
    "type": "object",
    "properties": {"engage": {"type": "boolean", "default": True}},
}
ESTOP_RESPONSE_SCHEMA = {
    "title": "bilateral/EstopResponse",
    "type": "object",
    "properties": {"ok": {"type": "boolean"}, "engaged": {"type": "boolean"},
                   "latched": {"type": "boolean"}},
}


class LiveControl:
    """The live stream's server listener when control is on (see the module doc)."""

    def __init__(self, sup: Supervisor, token: str | None = None):
        self.sup = sup
        self.token = token.encode() if token else None
        self.server: Any = None
        self._lock = threading.Lock()
        self._authorized: set[int] = set()     # client ids that gave the token; under _lock
        self._wrong: set[int] = set()          # ids that gave a wrong one (said once); _lock
        self._setting = False                   # a set is in progress; under _lock
        self._statuses = TokenBucket(STATUS_BURST, STATUS_RATE)   # under _lock

    # -- wiring (LiveStream)

    def attach(self, server: Any) -> None:
        self.server = server

    def services(self) -> list:
        import foxglove
        from foxglove.websocket import MessageSchema, Service, ServiceSchema

        def schema(s: dict) -> MessageSchema:
            return MessageSchema(encoding="json", schema=foxglove.Schema(
                name=s["title"], encoding="jsonschema", data=json.dumps(s).encode()))

        return [Service(ESTOP_SERVICE, schema=ServiceSchema(
            "bilateral/Estop", request=schema(ESTOP_REQUEST_SCHEMA),
            response=schema(ESTOP_RESPONSE_SCHEMA)), handler=self._estop)]

    # -- the e-stop service (the SDK's service thread)

    def _estop(self, req: Any) -> bytes:
        payload = bytes(req.payload)
        if len(payload) > MAX_REQUEST_BYTES:
            raise ValueError(f"request over {MAX_REQUEST_BYTES} bytes")
        engage = True
        if payload.strip():
            try:
                body = json.loads(payload)
            except (ValueError, RecursionError):
                body = None
            if not isinstance(body, dict) or not isinstance(body.get("engage", True), bool):
                # an unreadable request still stops the rig: a stop must not be lost to a typo
                self.sup.commands.handle({"cmd": "estop", "engage": True})
                raise ValueError('expected {"engage": true|false}; the e-stop was engaged')
            engage = body.get("engage", True)
        if not engage and self.token is not None and not self._is_authorized(req.client_id):
            # releasing is not the safe direction: it takes the token, as a gain does
            raise PermissionError("releasing the e-stop takes the live control token (set the "
                                  f"parameter {TOKEN_PARAMETER} first)")
        r = self.sup.commands.handle({"cmd": "estop", "engage": engage})
        assert isinstance(r, dict)   # an e-stop is answered at once
        if not r.get("ok"):
            raise RuntimeError(r.get("error", "e-stop failed"))
        return json.dumps({"ok": True, "engaged": engage,
                           "latched": bool(r.get("latched"))}).encode()

    # -- parameters (the SDK's callback threads)

    def on_get_parameters(self, client: Any, param_names: list[str],
                          request_id: str | None = None) -> list:
        return self._values(param_names)

    def on_set_parameters(self, client: Any, parameters: list,
                          request_id: str | None = None) -> list:
        if len(parameters) > MAX_PARAMETERS:
            self._status(f"refused: {len(parameters)} parameters in one request; at most "
                         f"{MAX_PARAMETERS}", error=True)
            return self._values([])
        todo: list[tuple[str, str]] = []
        problems: list[str] = []
        for p in parameters:
            name = str(p.name)[:80]
            value = p.get_value()
            if name == TOKEN_PARAMETER:
                problems += self._login(client.id, value)
                continue
            if name not in LIVE_KEYS:
                problems.append(f"set {name}: only {', '.join(LIVE_KEYS)} can change while "
                                "running")
                continue
            if self.token is not None and not self._is_authorized(client.id):
                problems.append(f"refused: set {name}: this connection has not given the live "
                                f"control token (set the parameter {TOKEN_PARAMETER} first)")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                problems.append(f"set {name}: expected a finite number, got {value!r:.40}")
                continue
            todo.append((name, repr(float(value))))
        if problems:
            self._status("; ".join(problems), error=True)
        if todo:
            self._start_set(todo)
        return self._values([])

    def on_subscribe(self, client: Any, channel: Any) -> None:
        return None

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        return None

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        return None

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        return None

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        return None

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        return None

    def on_connection_graph_subscribe(self) -> None:
        return None

    def on_connection_graph_unsubscribe(self) -> None:
        return None

    # -- helpers

    def _login(self, client_id: int, value: Any) -> list[str]:
        """The token check; what to say about it (nothing when it is right)."""
        raw = value.encode() if isinstance(value, str) else b""
        ok = (self.token is not None and len(raw) <= MAX_TOKEN_BYTES
              and hmac.compare_digest(raw, self.token))
        with self._lock:
            first_wrong = not ok and client_id not in self._wrong
            if ok:
                self._authorized.add(client_id)
            else:
                self._authorized.discard(client_id)
                self._wrong.add(client_id)
        if self.token is None:
            return ["auth.token: this run takes no token (it listens on loopback only)"]
        if ok:
            return []
        if first_wrong:
            self.sup.events.put("warning", f"live client {client_id}: wrong control token")
        return ["refused: auth.token: wrong token"]

    def _is_authorized(self, client_id: int) -> bool:
        with self._lock:
            return client_id in self._authorized

    def _start_set(self, todo: list[tuple[str, str]]) -> None:
        with self._lock:
            if self._setting:
                busy = True
            else:
                busy, self._setting = False, True
        if busy:
            self._status("busy: another live set is being checked; try again when it is done",
                         error=True)
            return
        threading.Thread(target=self._set_all, args=(todo,), name="bilateral-live-set",
                         daemon=True).start()

    def _set_all(self, todo: list[tuple[str, str]]) -> None:
        try:
            for key, value in todo:
                r = self.sup.commands.handle({"cmd": "set", "key": key, "value": value})
                if isinstance(r, Future):
                    r = r.result(SET_TIMEOUT_S)
                # a gate check's outcome is never held back: one a check, and checks run one
                # at a time
                if r.get("ok"):
                    self._status(f"set {key}={value}: {r.get('gate', '')}", always=True)
                else:
                    self.sup.events.put("warning", f"live set {key}={value}: {r.get('error')}")
                    self._status(str(r.get("error")), error=True, always=True)
        except Exception as e:  # noqa: BLE001 - a bug: said to the client, the run goes on
            self._status(f"set: internal error: {type(e).__name__}: {e}", error=True)
        finally:
            with self._lock:
                self._setting = False
            self._publish_values()

    def _values(self, names: list[str]) -> list:
        import foxglove

        c = self.sup.cfg.controller
        want = set(names) if names else set(LIVE_KEYS)
        return [foxglove.Parameter(k, value=float(getattr(c, k.split(".")[-1])),
                                   type=foxglove.ParameterType.Float64)
                for k in LIVE_KEYS if k in want]

    def _publish_values(self) -> None:
        if self.server is not None:
            self.server.publish_parameter_values(self._values([]))

    def _status(self, message: str, error: bool = False, always: bool = False) -> None:
        """A status to every client, within the rate limit (``always``: past it); what the
        limit held back is counted and said with the next one that goes out."""
        from foxglove import StatusLevel

        if self.server is None:
            return
        with self._lock:
            held = self._statuses.take(always)
        if held is None:
            return
        if held:
            message += f" ({held} earlier status messages held back: too many requests)"
        self.server.publish_status(message[:1000],
                                   StatusLevel.Error if error else StatusLevel.Info)
