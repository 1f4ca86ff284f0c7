"""`bilateral ctl`: one request to a running `bilateral run` over its control socket."""

from __future__ import annotations

import os
import sys

from ..errors import EXIT_BAD_INPUT, EXIT_BUSY, EXIT_FAILED, EXIT_OK, EXIT_REFUSED
from .common import say


def add_parser(sub) -> None:
    c = sub.add_parser("ctl", help="talk to a running `bilateral run`")
    c.add_argument("action", choices=("status", "estop", "reset", "set", "stop"))
    c.add_argument("assignment", nargs="?", metavar="KEY=VALUE",
                   help="for set, e.g. controller.kp=7")
    c.add_argument("--release", action="store_true", help="with estop: release it")
    c.add_argument("--socket", help="control socket path")
    c.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after this many seconds, retrying while the daemon is busy "
                        "(default 5; 20 for set, which waits for the stability gate)")
    c.add_argument("--json", action="store_true", help="print the raw reply")
    c.set_defaults(func=cmd_ctl)


def cmd_ctl(args) -> int:
    """Exit codes: 0 done; 1 no daemon, no reply within --timeout, or the request failed
    (e.g. a refused reset); 2 bad input (the message starts `ctl set:`); 3 refused by the
    stability gate; 4 busy (another `set` or `reset` is in progress: try again)."""
    import json

    from ..analysis import gate_worker
    from ..rt import control_client as ctl_client
    from ..rt.host import default_socket_path

    if args.socket == "":
        say("ctl", "--socket: an empty path")
        return EXIT_BAD_INPUT
    path = default_socket_path() if args.socket is None else args.socket
    if len(os.fsencode(path)) > 107:   # sun_path holds 108 bytes with its terminating NUL
        say("ctl", f"--socket: the path is {len(os.fsencode(path))} bytes; a Unix socket path "
            "has at most 107")
        return EXIT_BAD_INPUT
    timeout = args.timeout
    if timeout is None:   # a set waits for the gate worker, which has a budget of its own
        timeout = ctl_client.DEFAULT_TIMEOUT_S + (gate_worker.WALL_LIMIT_S + 5.0
                                                  if args.action == "set" else 0.0)
    if not (timeout > 0 and timeout < 1e6):
        say("ctl", f"--timeout must be > 0 and < 1e6 s, got {timeout:g}")
        return EXIT_BAD_INPUT
    req: dict = {"cmd": args.action}
    if args.action == "estop":
        req["engage"] = not args.release
    if args.action == "set":
        if not args.assignment or "=" not in args.assignment:
            print("ctl set: expected KEY=VALUE, e.g. controller.kp=7", file=sys.stderr)
            return EXIT_BAD_INPUT
        req["key"], req["value"] = args.assignment.split("=", 1)
        from ..config import MAX_SET_BYTES

        if len(args.assignment.encode()) > MAX_SET_BYTES:
            # said here, as bad input: the daemon would only see an over-long request line
            print(f"ctl set: the assignment is longer than {MAX_SET_BYTES // 1024} KiB",
                  file=sys.stderr)
            return EXIT_BAD_INPUT
    elif args.assignment is not None:
        say("ctl", f"{args.action} takes no KEY=VALUE")
        return EXIT_BAD_INPUT
    try:
        reply = ctl_client.request(path, req, timeout=timeout)
    except ctl_client.CtlError as e:
        say("ctl", str(e))
        return EXIT_FAILED
    if args.json:
        print(json.dumps(reply, indent=2))
    elif args.action == "status" and reply.get("ok") and isinstance(reply.get("status"), dict):
        st = reply["status"]
        lat = [st.get(k, 0) for k in ("last_latency_ns", "max_latency_ns")]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in lat):
            say("ctl", f"{path}: a status reply with latencies that are not numbers: not a "
                "bilateral run?")
            return EXIT_FAILED
        print(f"state {st.get('state_name')}  periods {st.get('periods')}  overruns "
              f"{st.get('overruns')}  missed {st.get('missed')}  drops {st.get('drops')}  "
              f"latency last {lat[0] / 1e3:.0f} us max {lat[1] / 1e3:.0f} us  fault "
              f"{st.get('fault_names')}")
    elif reply.get("ok"):
        print("ok" + (f": {reply['gate']}" if "gate" in reply else ""))
    if reply.get("ok"):
        return EXIT_OK
    error = " ".join(str(reply.get("error", "failed")).split())
    reason = reply.get("reason")
    if reason == "bad_input":
        print(error if error.startswith("ctl ") else f"ctl {args.action}: {error}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    say("ctl", error)
    return EXIT_REFUSED if reason == "refused" else EXIT_BUSY if reason == "busy" else EXIT_FAILED

