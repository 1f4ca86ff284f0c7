"""`ctl set` checked out of the daemon: parse the override, validate it, run the stability
gate, in a subprocess with a memory and time budget.

The value of `ctl set KEY=VALUE` comes from any local client of the control socket.  Parsing
it (YAML) and gating the result (eigenvalue scans) cost time and memory that depend on it, and
the daemon's memory is mlocked and its drain thread beats the loop's heartbeat.  So the daemon
runs neither: `check` starts ``python -m bilateral.analysis.gate_worker``, which limits its
own address space (RLIMIT_AS), CPU time (RLIMIT_CPU) and priority before it reads anything;
`check` kills it at a wall-clock backstop.  A value that blows the budget costs the worker,
never the run.

Protocol: one JSON object on stdin, ``{"config": Config.to_dict(), "source": str,
"key": str, "value": str}``; one JSON object on stdout: ``{"ok": true, "controller": {kp, kv,
kd, pe}, "T_max": float, "gate": str}`` or ``{"ok": false, "reason": "bad_input" | "refused" |
"failed", "error": str}``.  Errors start ``ctl set:`` and name the key.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

MEMORY_LIMIT = 1 << 30     # bytes of address space for the worker (numpy and scipy take ~250 MB)
# The budget is CPU time (RLIMIT_CPU, set by the worker itself): a value that costs too much
# is refused for what it costs, not for how loaded the machine is.  The worker runs at nice
# 10, so on a busy machine its wall time can be many times its CPU time; the wall-clock
# limit only backstops a worker that is stuck without spending CPU.
TIME_LIMIT_S = 10.0
WALL_LIMIT_S = 120.0
MAX_INPUT = 4 << 20
MAX_OUTPUT = 1 << 20
LIVE = ("kp", "kv", "kd", "pe")
LABEL = "ctl set"


def _key(key: str) -> str:
    key = key if key.isprintable() else repr(key)
    return key if len(key) <= 80 else key[:77] + "..."


def check(cfg, key: str, value: str, timeout: float = TIME_LIMIT_S,
          memory: int = MEMORY_LIMIT, wall: float = WALL_LIMIT_S) -> dict:
    """Gate ``cfg`` with ``key=value`` in a worker; the reply as described above."""
    payload = json.dumps({"config": cfg.to_dict(), "source": cfg.source, "key": key,
                          "value": value}, allow_nan=True).encode()
    if len(payload) > MAX_INPUT:
        return {"ok": False, "reason": "bad_input",
                "error": f"{LABEL}: {_key(key)}: value too long"}
    env = dict(os.environ)
    # one BLAS thread: the worker must not take both cores from the loop and its supervisor
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pkg_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                    else "")
    try:
        # no preexec_fn: subprocess can then vfork, which does not copy the daemon's (mlocked)
        # page tables; the worker sets its own limits first thing
        proc = subprocess.Popen([sys.executable, "-m", "bilateral.analysis.gate_worker",
                                 "--memory", str(int(memory)), "--cpu", repr(float(timeout))],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, env=env, close_fds=True)
    except OSError as e:
        return {"ok": False, "reason": "failed",
                "error": f"{LABEL}: cannot start the gate worker: {e.strerror or e}"}
    try:
        out, err = proc.communicate(payload, timeout=wall)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return {"ok": False, "reason": "failed",
                "error": f"{LABEL}: {_key(key)}: checking the value took over {wall:g} s; "
                         "not applied"}
    if proc.returncode in (-signal.SIGXCPU, -signal.SIGKILL):
        return {"ok": False, "reason": "failed",
                "error": f"{LABEL}: {_key(key)}: checking the value took over {timeout:g} s "
                         "of CPU; not applied"}
    if proc.returncode == 0 and len(out) <= MAX_OUTPUT:
        try:
            reply = json.loads(out.decode())
        except ValueError:
            reply = None
        if isinstance(reply, dict) and isinstance(reply.get("ok"), bool) and _sane(reply):
            return reply
    last = err.decode(errors="replace").strip().splitlines()[-1:] or [""]
    if last[0].startswith("MemoryError"):   # it ran out even while answering
        return {"ok": False, "reason": "bad_input",
                "error": f"{LABEL}: {_key(key)}: the value needs over {memory >> 20} MiB to "
                         "read; not applied"}
    how = (f"killed by signal {-proc.returncode}" if proc.returncode < 0
           else f"exit {proc.returncode}")
    return {"ok": False, "reason": "failed",
            "error": f"{LABEL}: {_key(key)}: the gate worker failed ({how}"
                     + (f": {last[0][:200]}" if last[0] else "") + "); not applied"}


def _sane(reply: dict) -> bool:
    if not reply["ok"]:
        return isinstance(reply.get("error"), str) and reply.get("reason") in (
            "bad_input", "refused", "failed")
    c = reply.get("controller")
    return (isinstance(c, dict) and set(c) == set(LIVE)
            and all(isinstance(c[k], (int, float)) and not isinstance(c[k], bool)
                    and math.isfinite(c[k]) for k in LIVE)
            and isinstance(reply.get("T_max"), (int, float)) and isinstance(reply.get("gate"), str))


# ---- the worker ------------------------------------------------------------------------------

def _work(req: dict) -> dict:
    from .. import config
    from ..errors import ConfigError
    from .gate import gate

    key, value = str(req["key"]), str(req["value"])
    try:
        cfg = config.load_dict(req["config"], str(req.get("source", "<daemon>")))
    except ConfigError as e:   # the daemon's own config: cannot happen unless it is a bug
        return {"ok": False, "reason": "failed", "error": f"{LABEL}: the running config: {e}"}
    try:
        new = config.with_overrides(cfg, [f"{key}={value}"])
    except ConfigError as e:
        return {"ok": False, "reason": "bad_input", "error": f"{LABEL}: {e.key}: {e.problem}"}
    g = gate(new)
    if not g.ok:
        return {"ok": False, "reason": "refused",
                "error": f"refused by the stability gate: {g.message}"}
    c = new.controller
    return {"ok": True, "controller": {k: float(getattr(c, k)) for k in LIVE},
            "T_max": float(g.T_max), "gate": g.message}


def main(argv=None) -> int:
    import argparse
    import resource

    p = argparse.ArgumentParser(prog="python -m bilateral.analysis.gate_worker")
    p.add_argument("--memory", type=int, default=MEMORY_LIMIT)
    p.add_argument("--cpu", type=float, default=TIME_LIMIT_S)
    args = p.parse_args(argv)
    # limits before reading the request: everything after is within the budget (the CPU
    # limit counts the start-up too; SIGXCPU at the soft limit, SIGKILL a second later)
    resource.setrlimit(resource.RLIMIT_AS, (args.memory, args.memory))
    cpu = max(1, math.ceil(args.cpu))
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
    try:
        os.nice(10)      # below the daemon's drain thread, which beats the heartbeat
    except OSError:
        pass
    key = "?"
    try:
        req = json.loads(sys.stdin.buffer.read(MAX_INPUT + 1).decode())
        key = _key(str(req.get("key", "?")))
        reply = _work(req)
    except MemoryError:
        reply = {"ok": False, "reason": "bad_input",
                 "error": f"{LABEL}: {key}: the value needs over {args.memory >> 20} MiB to "
                          "read; not applied"}
    except RecursionError:
        reply = {"ok": False, "reason": "bad_input",
                 "error": f"{LABEL}: {key}: the value is nested too deeply"}
    except Exception as e:  # noqa: BLE001 - one line back to the daemon, never a traceback
        reply = {"ok": False, "reason": "failed",
                 "error": f"{LABEL}: {key}: {type(e).__name__}: {str(e)[:200]}"}
    sys.stdout.write(json.dumps(reply) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
