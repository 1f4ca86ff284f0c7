"""Stability over a channel whose delay varies: a necessary and a sufficient condition.

The channel (issue 14): per direction the packet sent at sample k carries that side's sample
k; it has an integer delay d[k] >= 0 and may be lost.  At receiver sample j the controller
uses the newest packet that has arrived, s(j) = max{k <= j : k + d[k] <= j, k not lost}, and
holds it until a newer one arrives.  Its AGE a(j) = j - s(j) is the delay actually applied at
j: the controller reads the far side's sample j - a(j) where a constant delay d reads j - d.
Ages are bounded by the channel's timeout A_max (beyond it the loop faults), a(j+1) <= a(j)
+ 1 always, and a loss is just a larger age.  So the loop over such a channel is the switched
system x[k+1] = A_{a1(k), a2(k)} x[k] on one common state: delay lines of the fixed lengths
(A1max, A2max), the controller reading the entries of the current ages
(linear_loop.closed_loop_ages).

* **Necessary**: every constant delay pair (d1, d2) in the range is a channel the network can
  produce, so each must be stable: its exact T_max and its spectral radius at the period
  (limits.find_limit, every mode, as ``analyze`` does for the configured delays).
* **Sufficient**, for ARBITRARY switching of the ages within [d_min, A_max] per direction: a
  common quadratic Lyapunov function, P > 0 with A_i' P A_i - P < 0 for every age pair i,
  found by an LMI (cvxpy, solver Clarabel) and verified afterwards with numpy.  It ignores
  a(j+1) <= a(j) + 1, so it covers more sequences than a channel can produce: conservative.
  Where none is found that is not a proof of instability; a search over short realisable
  periodic age patterns then looks for one whose product grows (a proof, for that pattern).
* **Rigid-body drift**: where nothing grounds the sides (released-free), every A_i has the
  eigenvalue 1 with the same eigenvector e (both sides displaced together, the lines too).
  In an orthonormal basis [e/|e|, Q] every A_i is block upper-triangular, so the motion off
  e, z = Q' x, obeys z[k+1] = (Q' A_i Q) z[k] whatever the switching, and the drift along e
  is driven by z only.  The LMI is posed on z: stability of z is what ``analyze`` calls stable
  in that mode (the drift converges to an offset when z decays exponentially).
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import replace

import numpy as np
import scipy.linalg

from ..config import Config
from .limits import find_limit
from .linear_loop import LinearLoop, closed_loop_ages, is_stable, spectral_radius, spectrum

SOLVER = "CLARABEL"
# Why Clarabel: an interior-point conic solver (SCS, the other one cvxpy brings, is a
# first-order method whose 1e-4..1e-6 accuracy is too coarse for a certificate whose margins
# are 1 - rho^2 ~ 1e-3 of P).  The answer is verified with numpy either way.
MAX_STATES = 80          # the LMI's state dimension (after the rigid-body reduction)
MAX_MODES = 121          # age pairs, e.g. [0, 10] x [0, 10]
MAX_WORK = 400_000       # modes x states^2: about 10 s of Clarabel on this machine
BALANCE_CLIP = 64.0      # the diagonal scaling's range (balance)
CYCLE_EVALS = 5_000      # periodic patterns tried where the LMI finds nothing

CERTIFIED = "certified"
NOT_FOUND = "no common quadratic Lyapunov function found (not a proof of instability)"
MODE_UNSTABLE = "no common quadratic Lyapunov function can exist: an age pair alone is unstable"
SOLVER_FAILED = "solver failure"
REFUSED = "refused: problem too large"
MAX_LIMIT_PAIRS = 64   # constant pairs given a T_max each; beyond, the spectral radius at T only


def _loop(cfg_or_loop: Config | LinearLoop) -> LinearLoop:
    return cfg_or_loop if isinstance(cfg_or_loop, LinearLoop) else LinearLoop.from_config(
        cfg_or_loop)


def _check_range(name: str, r: tuple[int, int], top: int) -> tuple[int, int]:
    lo, hi = int(r[0]), int(r[1])
    if not 0 <= lo <= hi:
        raise ValueError(f"{name} delay range {r}: need 0 <= d_min <= d_max")
    if top < hi:
        raise ValueError(f"{name} max age {top} is below its d_max {hi}: every packet that "
                         "late would fault the loop")
    return lo, hi


# ---- the necessary condition: every constant pair -----------------------------------------

def constant_pairs(loop: LinearLoop, T: float, forward: tuple[int, int],
                   backward: tuple[int, int]) -> list[dict]:
    """For every constant pair (d1, d2) in the ranges, every mode: the spectral radius at T
    and the exact T_max (limits.find_limit, as ``analyze`` has it for the configured pair)."""
    rows = []
    n_pairs = (forward[1] - forward[0] + 1) * (backward[1] - backward[0] + 1)
    with_limits = n_pairs <= MAX_LIMIT_PAIRS
    for d1 in range(forward[0], forward[1] + 1):
        for d2 in range(backward[0], backward[1] + 1):
            lp = replace(loop, d1=d1, d2=d2)
            if not with_limits:
                # too many pairs for a T_max each (seconds apiece): stability at T only
                rhos = {m: spectral_radius(lp, T, m) for m in lp.modes()}
                rows.append({"forward": d1, "backward": d2,
                             "modes": {m: {"spectral_radius": r, "T_max": None}
                                       for m, r in rhos.items()},
                             "T_max": None, "critical_mode": None,
                             "stable": all(is_stable(r) for r in rhos.values())})
                continue
            lims = {m: find_limit(lp, m, T) for m in lp.modes()}
            crit = min(lims, key=lambda m: lims[m].T_max)
            tm = lims[crit].T_max
            rows.append({"forward": d1, "backward": d2,
                         "modes": {m: {"spectral_radius": lim.spectral_radius,
                                       "T_max": None if math.isinf(lim.T_max) else lim.T_max}
                                   for m, lim in lims.items()},
                         "T_max": None if math.isinf(tm) else tm,
                         "critical_mode": None if math.isinf(tm) else crit,
                         "stable": all(is_stable(lim.spectral_radius)
                                       for lim in lims.values())})
    return rows


# ---- the switched system -----------------------------------------------------------------

def age_pairs(forward: tuple[int, int], backward: tuple[int, int],
              max_age: tuple[int, int]) -> list[tuple[int, int]]:
    """Every (a1, a2) the switched system may be in: [d_min, A_max] per direction."""
    return [(a1, a2) for a1 in range(forward[0], max_age[0] + 1)
            for a2 in range(backward[0], max_age[1] + 1)]


def mode_matrices(loop: LinearLoop, T: float, mode: str, pairs: list[tuple[int, int]],
                  max_age: tuple[int, int]):
    """[A_i] on the common state (lines of lengths max_age) and the rigid-body e (or None)."""
    mats, e = [], None
    for p in pairs:
        A, e = closed_loop_ages(loop, T, mode, max_age, p)
        mats.append(A)
    return mats, e


def reduce(mats: list[np.ndarray], e: np.ndarray | None) -> list[np.ndarray]:
    """The matrices on the motion off the common rigid-body direction e: Q' A_i Q with Q an
    orthonormal basis of e's orthogonal complement (exact because A_i e = e for every i,
    checked).  e None: the matrices as they are."""
    if e is None:
        return list(mats)
    n = len(e)
    for A in mats:
        if not np.allclose(A @ e, e, rtol=0, atol=1e-9 * max(1.0, np.abs(A).max())):
            raise ValueError("the rigid-body direction is not an eigenvector of every mode")
    basis, _ = np.linalg.qr(np.column_stack([e, np.eye(n)]))
    Q = basis[:, 1:n]
    return [Q.T @ A @ Q for A in mats]


def balance(mats: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """One diagonal similarity for all the matrices (LAPACK's balancing of sum |A_i|, powers
    of 2, so exact in floating point): positions, velocities over T and forces come to
    comparable norms, and the LMI's conditioning with them.  Clipped to [1/64, 64]: a
    direction almost nothing reads would otherwise be scaled by 2^37, and a certificate found
    there could not be checked in the loop's own coordinates.  Returns (D^-1 A_i D, diag D)."""
    S = sum(np.abs(A) for A in mats)
    _, (scale, _) = scipy.linalg.matrix_balance(S, permute=False, separate=True)
    scale = np.clip(scale, 1.0 / BALANCE_CLIP, BALANCE_CLIP)
    return [A * (1.0 / scale)[:, None] * scale[None, :] for A in mats], scale


def verify(P: np.ndarray, mats: list[np.ndarray]) -> dict:
    """The certificate checked with numpy: P > 0 and A_i' P A_i - P < 0 for every i, each
    beyond a bound on the rounding of the check itself (componentwise: n eps (|A|'|P||A| +
    |P|) for the product, n eps |D| for the eigenvalues); and the decay rate it proves,
    sqrt(1 - min_i mu_i / lambda_max(P)) per sample (mu_i: the smallest eigenvalue of P -
    A_i' P A_i)."""
    P = 0.5 * (P + P.T)
    n = P.shape[0]
    eps = n * np.finfo(float).eps
    lam = np.linalg.eigvalsh(P)
    worst = -math.inf
    slack = math.inf
    mus = []
    for A in mats:
        D = A.T @ P @ A - P
        D = 0.5 * (D + D.T)
        top = float(np.linalg.eigvalsh(D)[-1])
        err = eps * (np.linalg.norm(np.abs(A).T @ np.abs(P) @ np.abs(A) + np.abs(P), 2)
                     + np.linalg.norm(D, 2))
        worst = max(worst, top)
        slack = min(slack, -top - err)
        mus.append(-top)
    ok = bool(lam[0] > eps * lam[-1] and slack > 0)
    rate = math.sqrt(max(0.0, 1.0 - min(mus) / float(lam[-1]))) if ok else None
    return {"ok": ok, "P_min_eig": float(lam[0]), "P_max_eig": float(lam[-1]),
            "worst_decrease_eig": worst, "slack_over_rounding": slack,
            "decay_rate_bound": rate}


def precondition(mats: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """Coordinates in which every mode is already nearly contractive: P0 = the mean of each
    mode's own Lyapunov solution X_i (A_i' X_i A_i - X_i = -I), normalised, and y = L' x with
    P0 = L L'.  With a slow mode (rho ~ 0.999 at a short period) and fast line states in one
    state, the LMI posed in the raw coordinates is too ill-conditioned for the solver (it
    fails or stops 'inaccurate'); here P = I is already close for every mode.  Needs every
    A_i Schur (checked before).  Returns ([L' A_i L^-T], W) with A~_i = W^-1 A_i W."""
    n = mats[0].shape[0]
    P0 = np.zeros((n, n))
    for A in mats:
        X = scipy.linalg.solve_discrete_lyapunov(A.T, np.eye(n))
        P0 += X / np.linalg.norm(X, 2)
    P0 = 0.5 * (P0 + P0.T) / len(mats)
    L = np.linalg.cholesky(P0)
    W = np.linalg.inv(L.T)
    return [L.T @ A @ W for A in mats], W


def solve_lmi(mats: list[np.ndarray], solver: str = SOLVER) -> dict:
    """The largest margin s with P >= s I and A_i' P A_i - P <= -s I for every i, over P
    with trace(P) = n.  Always feasible and bounded (s may come out negative), so the solver
    has a well-posed problem whatever the answer; s > 0 is a certificate (then verified),
    s <= 0 means no common quadratic Lyapunov function (to the solver's accuracy).
    Returns {"status", "P" (or None), "margin", "solver_status"}."""
    import cvxpy as cp

    n = mats[0].shape[0]
    P = cp.Variable((n, n), symmetric=True)
    s = cp.Variable()
    eye = np.eye(n)
    cons = [P >> s * eye, cp.trace(P) == n]
    for A in mats:
        M = A.T @ P @ A - P
        cons.append(0.5 * (M + M.T) << -s * eye)
    prob = cp.Problem(cp.Maximize(s), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # "solution may be inaccurate": verified below
            prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        return {"status": SOLVER_FAILED, "P": None, "margin": None,
                "solver_status": f"{type(exc).__name__}: {exc}"}
    st = prob.status
    if P.value is None or s.value is None:
        return {"status": SOLVER_FAILED, "P": None, "margin": None, "solver_status": st}
    margin = float(s.value)
    return {"status": "solved" if margin > 0 else NOT_FOUND, "P": np.asarray(P.value),
            "margin": margin, "solver_status": st}


def realisable(cycle: list[tuple[int, int]]) -> bool:
    """A periodic age pattern a channel can produce: a(j+1) <= a(j) + 1 in each direction,
    the wrap from the last sample to the first included."""
    return all(b[0] <= a[0] + 1 and b[1] <= a[1] + 1
               for a, b in zip(cycle, cycle[1:] + cycle[:1], strict=True))


def cycle_growth(mats_by_pair: dict, cycle: list[tuple[int, int]]) -> float:
    """rho(A_{c_p} ... A_{c_1})^(1/p): the growth per sample of the periodic pattern."""
    M = np.eye(next(iter(mats_by_pair.values())).shape[0])
    for p in cycle:
        M = mats_by_pair[p] @ M
    return float(np.max(np.abs(np.linalg.eigvals(M)))) ** (1.0 / len(cycle))


def find_growing_cycle(mats_by_pair: dict, max_len: int = 8, budget: int = CYCLE_EVALS):
    """The realisable periodic pattern of at most max_len samples with the largest growth per
    sample, by a depth-first walk over the allowed transitions (prefix products shared),
    within ``budget`` spectral-radius evaluations, shortest patterns first.  Each pattern is
    tried from its smallest rotation only.  Returns (growth, cycle) of the best, or None."""
    pairs = sorted(mats_by_pair)
    succ = {a: [b for b in pairs if b[0] <= a[0] + 1 and b[1] <= a[1] + 1] for a in pairs}
    best: tuple[float, list] | None = None
    evals = 0
    for length in range(1, max_len + 1):
        stack = [(p, [p], mats_by_pair[p]) for p in pairs]
        while stack:
            last, path, M = stack.pop()
            if len(path) == length:
                if path[0] in succ[last] and min(
                        tuple(path[i:] + path[:i]) for i in range(length)) == tuple(path):
                    evals += 1
                    g = float(np.max(np.abs(np.linalg.eigvals(M)))) ** (1.0 / length)
                    if best is None or g > best[0]:
                        best = (g, list(path))
                    if evals >= budget:
                        return best
                continue
            for b in succ[last]:
                if b >= path[0]:          # the first entry is the smallest of the pattern
                    stack.append((b, path + [b], mats_by_pair[b] @ M))
    return best


def _sizes(loop: LinearLoop, T: float, mode: str, pairs, max_age) -> tuple[int, str | None]:
    """(states of the LMI, a refusal message or None), before anything big is built."""
    A, e = closed_loop_ages(loop, T, mode, max_age, pairs[0])
    n = A.shape[0] - (e is not None)
    work = len(pairs) * n * n
    if n > MAX_STATES or len(pairs) > MAX_MODES or work > MAX_WORK:
        return n, (f"{len(pairs)} age pairs of {n} states (limits: {MAX_MODES} pairs, "
                   f"{MAX_STATES} states, {MAX_WORK} pairs x states^2, about 10 s of "
                   "solver): narrow the ranges or lower the timeout")
    return n, None


def certificate(loop: LinearLoop, T: float, mode: str, forward: tuple[int, int],
                backward: tuple[int, int], max_age: tuple[int, int]) -> dict:
    """The LMI of one mode, with the certificate in the loop's own coordinates: P_full with
    V(x) = x' P_full x (P_full e = 0 when the rigid body is factored out), the age pairs,
    their matrices and e, for anyone to check; plus the solver's answer and the check in
    the coordinates it was solved in.  No size limit and no stability pre-check here."""
    pairs = age_pairs(forward, backward, max_age)
    mats, e = mode_matrices(loop, T, mode, pairs, max_age)
    n = mats[0].shape[0]
    if e is None:
        Q = np.eye(n)
    else:
        basis, _ = np.linalg.qr(np.column_stack([e, np.eye(n)]))
        Q = basis[:, 1:n]
    red = reduce(mats, e)
    bal, scale = balance(red)
    pre, W = precondition(bal)
    sol = solve_lmi(pre)
    out = {"pairs": pairs, "mats": mats, "e": e, "solution": sol, "P_full": None,
           "check": None}
    if sol["P"] is not None:
        out["check"] = verify(sol["P"], pre)
        # z (reduced) = D y_bal, y_bal = W y_pre: V = y_pre' P y_pre, y_pre = (D W)^-1 Q' x
        M = np.linalg.solve(scale[:, None] * W, Q.T)
        out["P_full"] = M.T @ (0.5 * (sol["P"] + sol["P"].T)) @ M
    return out


def switched_mode(loop: LinearLoop, T: float, mode: str, forward: tuple[int, int],
                  backward: tuple[int, int], max_age: tuple[int, int],
                  search_cycles: bool = True) -> dict:
    """The LMI verdict of one exact-analysis mode (held/released x free/contact) for
    arbitrary switching of the ages within [d_min, A_max] per direction."""
    pairs = age_pairs(forward, backward, max_age)
    t0 = time.perf_counter()
    n, refusal = _sizes(loop, T, mode, pairs, max_age)
    out: dict = {"mode": mode, "age_pairs": len(pairs), "states": n,
                 "rigid_body_factored_out": None, "solver": SOLVER,
                 "worst_age_pair": None, "worst_spectral_radius": None}
    if refusal:
        out.update(status=REFUSED, certified=False, note=refusal)
        out["seconds"] = time.perf_counter() - t0
        return out
    mats, e = mode_matrices(loop, T, mode, pairs, max_age)
    red = reduce(mats, e)
    out["rigid_body_factored_out"] = e is not None
    radii = {p: float(np.max(np.abs(spectrum(A, e)))) for p, A in zip(pairs, mats, strict=True)}
    worst = max(radii, key=radii.__getitem__)
    out["worst_age_pair"] = list(worst)
    out["worst_spectral_radius"] = radii[worst]
    if not is_stable(radii[worst]):
        within = forward[0] <= worst[0] <= forward[1] and backward[0] <= worst[1] <= backward[1]
        out.update(status=MODE_UNSTABLE, certified=False,
                   note=(f"ages {worst} held constant have spectral radius {radii[worst]:.6g}"
                         + (": a constant delay pair in the range, so unstable under this "
                            "channel" if within else
                            ": a constant age beyond d_max, which only losses produce and not "
                            "for ever, so not a proof")))
        out["seconds"] = time.perf_counter() - t0
        return out
    bal, _ = balance(red)
    pre, _ = precondition(bal)
    sol = solve_lmi(pre)
    out["solver_status"] = sol["solver_status"]
    out["margin"] = sol["margin"]
    if sol["status"] == "solved":
        chk = verify(sol["P"], pre)
        out["check"] = chk
        if chk["ok"]:
            out.update(status=CERTIFIED, certified=True,
                       note=(f"P verified with numpy; every switching sequence decays at "
                             f"least as {chk['decay_rate_bound']:.9g}^k (in P's norm)"))
        else:
            out.update(status=SOLVER_FAILED, certified=False,
                       note=(f"the solver's margin {sol['margin']:.3g} does not verify with "
                             "numpy (inaccurate solution)"))
    elif sol["status"] == NOT_FOUND:
        out.update(status=NOT_FOUND, certified=False,
                   note=(f"best margin {sol['margin']:.3g} <= 0 ({sol['solver_status']})"))
    else:
        out.update(status=SOLVER_FAILED, certified=False, note=sol["solver_status"])
    if not out["certified"] and search_cycles:
        best = find_growing_cycle(dict(zip(pairs, red, strict=True)))
        if best is not None:
            g, cyc = best
            within = all(forward[0] <= a <= forward[1] and backward[0] <= b <= backward[1]
                         for a, b in cyc)
            out["worst_cycle"] = {"ages": [list(p) for p in cyc], "growth_per_sample": g,
                                  "diverges": g > 1.0 + 1e-9, "without_losses": within}
    out["seconds"] = time.perf_counter() - t0
    return out


# ---- a periodic age pattern as a channel trace --------------------------------------------

def delays_for_ages(ages: list[int]) -> list[int]:
    """Per-packet delays d[k] whose channel applies exactly these ages (s(j) = j - a(j) must
    be nondecreasing: a(j+1) <= a(j) + 1).  Packet s(j) arrives when it is first used; a
    packet the receiver skips arrives together with the newer one that skips it (so it
    never replaces a newer one).  Packets before s(0) are absent from the trace: d[k] is for
    k = s(0) .. s(len - 1)."""
    s = [j - a for j, a in enumerate(ages)]
    if any(b < a for a, b in itertools.pairwise(s)):
        raise ValueError("not realisable: an age grew by more than one sample")
    d: list[int] = []
    for j, k in enumerate(s):
        if j and k == s[j - 1]:
            continue                      # held: nothing new arrives at j
        start = s[j - 1] + 1 if j else k
        d.extend(j - kk for kk in range(start, k))   # skipped: arrive with packet k
        d.append(j - k)                   # packet k arrives when it is first used
    return d


def ages_from_delays(delays: list[int], lost: list[bool] | None = None,
                     first: int = 0) -> list[int | None]:
    """The channel's semantics, directly: at receiver sample j the newest packet k <= j with
    k + d[k] <= j that was not lost; its age j - k (None before any packet has arrived).
    Packet i of the list is packet first + i; ages for j = first .. first + len - 1."""
    lost = lost or [False] * len(delays)
    out: list[int | None] = []
    newest = None
    arrivals: dict[int, list[int]] = {}
    for i, (dk, lk) in enumerate(zip(delays, lost, strict=True)):
        if not lk:
            arrivals.setdefault(first + i + dk, []).append(first + i)
    for j in range(first, first + len(delays)):
        for k in arrivals.get(j, []):
            if newest is None or k > newest:
                newest = k
        out.append(None if newest is None else j - newest)
    return out


# A configuration stable for every constant delay pair in [0, 1] x [0, 1], in every mode, that
# diverges when both ages repeat 0, 1, 1 (docs/network.md, "Analysis for variable delay").
COUNTEREXAMPLE = {
    "preset": "paper-experiment",
    "overrides": ["period=0.022", "controller.kp=40", "controller.kv=0.07",
                  "controller.kd=2.5", "controller.velocity=difference",
                  "controller.filter_cutoff=null"],
    "forward": (0, 1), "backward": (0, 1), "max_age": (1, 1),
    "mode": "released-free",
    # (forward age, backward age) at receiver samples j = 0, 1, 2, repeated
    "ages": [(0, 0), (1, 1), (1, 1)],
}


def delay_trace(pattern: list[tuple[int, int]], repeats: int) -> dict:
    """The periodic age pattern as per-packet delays per direction, replayable as a delay
    trace (no losses): {"forward": [...], "backward": [...], "first_packet": {...}}; the
    channel applies exactly the pattern's ages from the first packet's arrival on."""
    out: dict = {"first_packet": {}}
    for i, name in enumerate(("forward", "backward")):
        ages = [p[i] for p in pattern] * repeats
        out[name] = delays_for_ages(ages)
        out["first_packet"][name] = -ages[0]
    return out


# ---- the report ---------------------------------------------------------------------------

def report(cfg_or_loop: Config | LinearLoop, T: float, forward: tuple[int, int],
           backward: tuple[int, int], max_age: tuple[int, int]) -> dict:
    """Both conditions for a channel with delays in ``forward`` x ``backward`` (samples) and
    ages up to ``max_age`` (the timeout, per direction), at period T.  JSON-ready."""
    loop = _loop(cfg_or_loop)
    forward = _check_range("forward", forward, int(max_age[0]))
    backward = _check_range("backward", backward, int(max_age[1]))
    max_age = (int(max_age[0]), int(max_age[1]))
    table = constant_pairs(loop, T, forward, backward)
    necessary = all(r["stable"] for r in table)
    switched = {m: switched_mode(loop, T, m, forward, backward, max_age)
                for m in loop.modes()}
    for v in switched.values():
        v.pop("seconds", None)
    certified = all(v["certified"] for v in switched.values())
    proof = [m for m, v in switched.items()
             if v.get("worst_cycle", {}).get("diverges")]
    if not necessary:
        bad = [r for r in table if not r["stable"]]
        verdict = (f"NOT STABLE under this channel: constant delay pair "
                   f"({bad[0]['forward']}, {bad[0]['backward']}) is unstable at the period")
    elif certified:
        verdict = ("STABLE under this channel: every constant pair is stable and a common "
                   "quadratic Lyapunov function covers arbitrary switching of the ages in "
                   "every mode")
    elif proof:
        verdict = (f"NOT STABLE under this channel: every constant pair is stable, but a "
                   f"periodic age pattern grows in mode {proof[0]}")
    else:
        verdict = ("INCONCLUSIVE: every constant pair is stable; no common quadratic "
                   "Lyapunov function was found in mode(s) "
                   + ", ".join(m for m, v in switched.items() if not v["certified"])
                   + " (not a proof of instability)")
    return {"period": T, "forward": list(forward), "backward": list(backward),
            "max_age": list(max_age), "solver": SOLVER,
            "constant_pairs": table, "necessary_holds": necessary,
            "switched": switched, "certified": certified, "verdict": verdict,
            "assumptions": [
                "ages switch arbitrarily within [d_min, A_max] per direction (the LMI "
                "ignores a(j+1) <= a(j) + 1, so it covers more than a channel produces)",
                "each exact-analysis mode separately: switching between held/released and "
                "free/contact is not analysed, as in the constant-delay analysis",
                "the linear model of the exact analysis (no quantisation, noise, saturation)"]}


def _ms(x):
    return "none < scan end" if x is None else f"{x * 1e3:.4g} ms"


def format_lines(rep: dict) -> list[str]:
    """The report as text lines for ``bilateral analyze``."""
    f, b, A = rep["forward"], rep["backward"], rep["max_age"]
    lines = [f"variable delay: forward {f[0]}..{f[1]}, backward {b[0]}..{b[1]} samples, "
             f"ages up to {A[0]} / {A[1]} (timeout), at {rep['period'] * 1e3:.4g} ms",
             "  necessary, every constant pair (exact T_max, worst mode; rho at T):"]
    for r in rep["constant_pairs"]:
        rho = max(v["spectral_radius"] for v in r["modes"].values())
        lines.append(f"      ({r['forward']}, {r['backward']})  T_max {_ms(r['T_max'])}"
                     f"{' (' + r['critical_mode'] + ')' if r['critical_mode'] else ''}"
                     f"  rho {rho:.6f}  {'stable' if r['stable'] else 'UNSTABLE'}")
    lines.append(f"  sufficient, arbitrary switching of the ages (common quadratic Lyapunov "
                 f"function, {rep['solver']}):")
    for m, v in rep["switched"].items():
        lines.append(f"      {m:<17} {v['status']}")
        lines.append(f"          {v['age_pairs']} age pairs, {v['states']} states"
                     f"{', rigid body factored out' if v['rigid_body_factored_out'] else ''}"
                     f"; worst constant age pair {tuple(v['worst_age_pair'])} rho "
                     f"{v['worst_spectral_radius']:.6f}")
        if v.get("note"):
            lines.append(f"          {v['note']}")
        c = v.get("worst_cycle")
        if c:
            lines.append(f"          worst periodic age pattern found (realisable"
                         f"{', no losses' if c['without_losses'] else ', needs losses'}): "
                         f"{' '.join(f'{a}/{b}' for a, b in c['ages'])}, growth "
                         f"{c['growth_per_sample']:.6f} per sample"
                         f"{': DIVERGES' if c['diverges'] else ''}")
    lines.append(f"  verdict: {rep['verdict']}")
    return lines
