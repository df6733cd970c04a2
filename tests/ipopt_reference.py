#!/usr/bin/env python3
"""Independent IPOPT reference for the trajectory optimiser of the `worker` crate.

The same NLP as the Rust side (issue 2), transcribed afresh with CasADi and solved
by IPOPT: exact Hessian (CasADi's default), MUMPS, one thread. It is used to
cross-check J and T of `worker solve` and to time the Rust optimiser against IPOPT on
the same cases, the same K and the same initial guess. Not part of CI.

Setup (once; tests/.venv is gitignored):

    python3 -m venv tests/.venv
    tests/.venv/bin/pip install -r tests/requirements-reference.txt

Usage (from the repository root; the worker binary is found at
target/release/worker, else target/debug/worker, or given with --worker PATH):

    tests/.venv/bin/python tests/ipopt_reference.py check-example
    tests/.venv/bin/python tests/ipopt_reference.py crosscheck --n 30 --seed 1 --objective qoc
    tests/.venv/bin/python tests/ipopt_reference.py crosscheck --n 30 --seed 1 --objective toc
    tests/.venv/bin/python tests/ipopt_reference.py bench --n 200 --seed 2 --objective qoc
    tests/.venv/bin/python tests/ipopt_reference.py bench --n 200 --seed 2 --objective toc
    tests/.venv/bin/python tests/ipopt_reference.py reference --n 200 --seed 0 --objective toc --out F

bench gives IPOPT its best start by default (--guess best): each case is solved from three
starts, the straight line with the distance-based T and with a fixed T = 3 s, and the worker's
own first guess (the flat outputs' path, flat_guess below), and the fastest converged run
counts (its time alone, not the three together); on TOC each start also runs both
continuations, the paper's and the worker's smoothed one (--continuation best), so six runs
compete. It prints the worker/IPOPT ratio of the median times next to both solvers' iteration
counts and J agreement; --compare OLD_WORKER times a second worker binary in the same
alternation (on a loaded machine the ratio moves with the load, so two builds compare only
inside one run).

bench also times FATROP (issue 26; --fatrop off skips it), the structure-exploiting interior
point for optimal control in CasADi's wheel, on the same NLP in stage form
(tests/fatrop_reference.py: the same defects, objectives, bounds, x0/target parameters,
initial guesses and continuations, at its best case by case as IPOPT); its NLP functions are
jit-compiled by gcc (--fatrop-jit FLAGS, default -O1; off for the virtual machine), built
and compiled before the timed alternation (about a minute per objective function on a loaded
2-core machine, 3 for TOC). Worker, IPOPT and FATROP alternate chunk by chunk; after the
lines above come FATROP's timing line, the worker/FATROP ratio, FATROP's J against IPOPT's and
the worker's against FATROP's, and a side-by-side table of median, mean, p99 and max time,
iterations and convergence. check-example solves the paper's example with FATROP too (both
TOC continuations; in the virtual machine unless --fatrop-jit is given).

The NLP (paper eq. 2, Tables 2 and 3):
  * state [x, vx, z, vz, theta], control [F, omega],
    xdot = [vx, F/m sin(theta) - beta vx, vz, F/m cos(theta) - g - beta vz, omega].
  * Hermite-Simpson, separated form: K nodes, 2K-1 uniformly spaced points
    (node k = point 2k, midpoint of interval k = point 2k+1), h = T/(K-1).
    Decision vector: [x, vx, z, vz, theta, F, omega] at every point, then T.
    Per interval: x_m - (x_k + x_k1)/2 - h/8 (f_k - f_k1) = 0 and
    x_k1 - x_k - h/6 (f_k + 4 f_m + f_k1) = 0. x(point 0) = x0, x(last) = target;
    x0 and target are NLP parameters, so each solver is built once and reused.
  * Bounds at every point: 0 <= F <= F_max, |omega| <= omega_max,
    |theta| <= theta_max; 0.2 <= T <= 10 s.
  * Running costs by Simpson quadrature, sum_k h/6 (L_k + 4 L_m + L_k1).
  * QOC: J = int F^2 + omega^2. TOC: stage 1 from the initial guess, J = T (the
    paper's continuation) or J = T + 0.1 int omega^2 + 1e-3 int F^2 (the worker's
    smoothed one), then stage 2 J = T + 0.1 int omega^2, warm started from stage 1's
    primal solution only (no multipliers: IPOPT re-initialises them, as for a cold
    start). The TOC figures are stage 2's J and T; its time is the sum of both stages.
  * Initial guess: states linear from x0 to target over the points, F = m g,
    omega = 0, T0 = 1 + 0.15 |pos0 - pos_f| + 0.1 |vel0 - vel_f|, clamped into the
    bounds; or the worker's flat-output guess at the same T0 (flat_guess).

crosscheck also re-evaluates each worker trajectory in this transcription (its
collocation, boundary and time-grid residuals and its J), and restarts IPOPT at each
converged worker solution with a tiny bound push: a genuine local optimum keeps IPOPT
there, which tells a different local optimum from a point the worker stopped short of.
IPOPT counts as converged only on Solve_Succeeded (not Solved_To_Acceptable_Level).

Timing: IPOPT's own wall time (CasADi stat t_wall_total, nlpsol construction
excluded); the worker's figure is the solve_ms it reports per case (ladder
retries included); FATROP's is the same CasADi stat, t_wall_total of its nlpsol call
(FATROP's own time_total excludes the interface's per-call solver set-up).
bench alternates chunks of cases between the solvers so that load from other processes on
a shared machine falls on all alike. IPOPT's function evaluations run in CasADi's SX
virtual machine (no JIT code generation); FATROP's are jit-compiled unless --fatrop-jit off.
FATROP counts as converged only on its Success flag (not StopAtAcceptablePoint).
"""

import os

# Must be set before CasADi loads MUMPS / BLAS so that IPOPT runs on one thread.
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

# Table 2 of the paper.
MASS = 0.38905
GRAVITY = 9.81
BETA = 0.5
THETA_MAX = math.pi / 4
F_MAX = 9.1
OMEGA_MAX = 35.0
T_MIN, T_MAX = 0.2, 10.0  # worker::transcription::FinalTimeBounds::default()
ALPHA = 0.1
# Weight of int F^2 in the smoothed TOC stage 1 (s/N^2), the worker's toc_thrust_smoothing.
TOC_SMOOTHING = 1e-3

# Table 3 of the paper: [x, vx, z, vz, theta].
STATE_SPACE_LOW = np.array([-10.0, -5.0, -10.0, -5.0, -math.pi / 4])
STATE_SPACE_HIGH = -STATE_SPACE_LOW

NX, NU = 5, 2
NW_POINT = NX + NU

IPOPT_OPTIONS = {
    "ipopt.tol": 1e-8,
    "ipopt.print_level": 0,
    "ipopt.max_iter": 3000,
    "ipopt.linear_solver": "mumps",
    "ipopt.sb": "yes",
    "print_time": False,
    "record_time": True,
}

# Paper example and its reference optimum (shared/FACTS.md).
EXAMPLE_X0 = [-5.0, 2.0, 0.0, 2.0, 0.0]
EXAMPLE_QOC_J, EXAMPLE_QOC_T, EXAMPLE_TOC_T = 30.343, 1.993, 1.659

# Relative change of J within which IPOPT restarted at a worker solution "stays there".
RESTART_TOL = 1e-6


def dynamics(s, u):
    x, vx, z, vz, theta = ca.vertsplit(s)
    thrust, omega = ca.vertsplit(u)
    return ca.vertcat(
        vx,
        thrust / MASS * ca.sin(theta) - BETA * vx,
        vz,
        thrust / MASS * ca.cos(theta) - GRAVITY - BETA * vz,
        omega,
    )


def hermite_simpson_defects(s_a, s_m, s_b, f_a, f_m, f_b, h):
    """Hermite (midpoint) and Simpson defects of one interval from its three points' states
    and flows; shared by this NLP and its stage form for FATROP (tests/fatrop_reference.py)."""
    return (s_m - (s_a + s_b) / 2 - h / 8 * (f_a - f_b),
            s_b - s_a - h / 6 * (f_a + 4 * f_m + f_b))


def objectives(big_t, simpson):
    """J of every stage name from T and `simpson`, which maps an integrand of the control
    u = [F, omega] to its Simpson quadrature over the horizon."""
    regularised = big_t + ALPHA * simpson(lambda u: u[1] ** 2)
    return {
        "qoc": simpson(lambda u: u[0] ** 2 + u[1] ** 2),
        "toc1": big_t,
        "toc1_smoothed": regularised + TOC_SMOOTHING * simpson(lambda u: u[0] ** 2),
        "toc2": regularised,
    }


def hermite_cubic(s, big_t, p0, v0, p1, v1):
    """The cubic in s = t / T from position p0 at velocity v0 to p1 at v1 over T = big_t: its
    position, velocity and acceleration at s (worker::problem::flat::cubic)."""
    m0, m1 = v0 * big_t, v1 * big_t
    pos = (2 * s**3 - 3 * s**2 + 1) * p0 + (s**3 - 2 * s**2 + s) * m0 \
        + (3 * s**2 - 2 * s**3) * p1 + (s**3 - s**2) * m1
    vel = ((6 * s**2 - 6 * s) * (p0 - p1) + (3 * s**2 - 4 * s + 1) * m0
           + (3 * s**2 - 2 * s) * m1) / big_t
    acc = ((12 * s - 6) * (p0 - p1) + (6 * s - 4) * m0 + (6 * s - 2) * m1) / big_t**2
    return pos, vel, acc


def neighbour_slopes(values, times):
    """Each value's slope between its neighbouring times, one-sided at the ends
    (worker::problem::flat::slopes)."""
    ahead = np.append(np.arange(1, len(values)), len(values) - 1)
    behind = np.insert(np.arange(len(values) - 1), 0, 0)
    return (values[ahead] - values[behind]) / (times[ahead] - times[behind])


def flat_guess(x0, target, times):
    """The worker's first guess (worker::problem::Quadcopter::flat_guess), written afresh: the
    position (x, z) as the cubic from x0's position and velocity to the target's over
    T = times[-1]; the thrust and pitch its acceleration needs under eq. 2 (F sin theta =
    m (ax + beta vx), F cos theta = m (az + g + beta vz)); the pitch bent by (1 - s)^2 and
    s^2 terms to start at x0's and end at the target's, omega its slope between neighbouring
    times; each clipped to its bounds."""
    big_t = times[-1]
    s = times / big_t
    x, vx, ax = hermite_cubic(s, big_t, x0[0], x0[1], target[0], target[1])
    z, vz, az = hermite_cubic(s, big_t, x0[2], x0[3], target[2], target[3])
    fx, fz = MASS * (ax + BETA * vx), MASS * (az + GRAVITY + BETA * vz)
    pitch = np.arctan2(fx, fz)
    theta = pitch + (x0[4] - pitch[0]) * (1 - s) ** 2 + (target[4] - pitch[-1]) * s**2
    theta = np.clip(theta, -THETA_MAX, THETA_MAX)
    thrust = np.clip(np.hypot(fx, fz), 0.0, F_MAX)
    omega = np.clip(neighbour_slopes(theta, times), -OMEGA_MAX, OMEGA_MAX)
    return np.column_stack([x, vx, z, vz, theta]), np.column_stack([thrust, omega])


class Transcription:
    """Hermite-Simpson NLP for K nodes with x0 and target as parameters p = [x0, target]."""

    def __init__(self, nodes):
        if nodes < 2:
            raise ValueError(f"--nodes: must be at least 2, got {nodes}")
        self.nodes = nodes
        self.points = 2 * nodes - 1
        self.nw = NW_POINT * self.points + 1
        w = ca.SX.sym("w", self.nw)
        p = ca.SX.sym("p", 2 * NX)
        big_t = w[-1]
        h = big_t / (nodes - 1)
        states = [w[NW_POINT * j : NW_POINT * j + NX] for j in range(self.points)]
        controls = [w[NW_POINT * j + NX : NW_POINT * (j + 1)] for j in range(self.points)]
        flows = [dynamics(s, u) for s, u in zip(states, controls)]

        constraints = [states[0] - p[:NX]]
        for k in range(nodes - 1):
            a, m, b = 2 * k, 2 * k + 1, 2 * k + 2
            constraints += hermite_simpson_defects(states[a], states[m], states[b],
                                                   flows[a], flows[m], flows[b], h)
        constraints.append(states[-1] - p[NX:])
        g = ca.vertcat(*constraints)

        def simpson(integrand):
            values = [integrand(u) for u in controls]
            return sum(
                h / 6 * (values[2 * k] + 4 * values[2 * k + 1] + values[2 * k + 2])
                for k in range(nodes - 1)
            )

        self.costs = objectives(big_t, simpson)
        self._nlp = {name: {"x": w, "p": p, "f": f, "g": g} for name, f in self.costs.items()}
        self.solvers = {
            name: ca.nlpsol(f"hs_{name}", "ipopt", nlp, IPOPT_OPTIONS) for name, nlp in self._nlp.items()
        }
        self._restart = {}
        # Used to re-evaluate the worker's trajectories in this transcription.
        self.evaluate = ca.Function(
            "evaluate", [w, p], [g, self.costs["qoc"], self.costs["toc2"]]
        )
        self.ng = g.shape[0]

        lower = np.full(self.nw, -np.inf)
        upper = np.full(self.nw, np.inf)
        for j in range(self.points):
            base = NW_POINT * j
            lower[base + 4], upper[base + 4] = -THETA_MAX, THETA_MAX
            lower[base + 5], upper[base + 5] = 0.0, F_MAX
            lower[base + 6], upper[base + 6] = -OMEGA_MAX, OMEGA_MAX
        lower[-1], upper[-1] = T_MIN, T_MAX
        self.lbw, self.ubw = lower, upper

    def initial_guess(self, x0, target, guess="distance"):
        """The start named in GUESSES: the straight line with T from the distance ("distance")
        or 3 s ("fixed-3s"), or the worker's flat-output guess at the distance T ("flat")."""
        x0, target = np.asarray(x0, float), np.asarray(target, float)
        dpos = math.hypot(x0[0] - target[0], x0[2] - target[2])
        dvel = math.hypot(x0[1] - target[1], x0[3] - target[3])
        big_t = 3.0 if guess == "fixed-3s" else 1.0 + 0.15 * dpos + 0.1 * dvel
        w = np.empty(self.nw)
        if guess == "flat":
            states, controls = flat_guess(x0, target, np.linspace(0.0, big_t, self.points))
        for j in range(self.points):
            base = NW_POINT * j
            if guess == "flat":
                w[base : base + NX], w[base + NX : base + NW_POINT] = states[j], controls[j]
            else:
                w[base : base + NX] = x0 + j / (self.points - 1) * (target - x0)
                w[base + 5], w[base + 6] = MASS * GRAVITY, 0.0
        w[-1] = big_t
        return np.clip(w, self.lbw, self.ubw)

    def pack(self, x, u, big_t):
        """Decision vector from per-point states, controls and T (as the worker prints them)."""
        x, u = np.asarray(x, float), np.asarray(u, float)
        if x.shape != (self.points, NX) or u.shape != (self.points, NU):
            raise ValueError(
                f"worker trajectory: expected x {self.points}x{NX} and u {self.points}x{NU}, "
                f"got x {x.shape} and u {u.shape} (is --nodes the same on both sides?)"
            )
        return np.concatenate([np.hstack([x, u]).ravel(), [big_t]])

    def _run(self, name, w0, p):
        solver = self.solvers[name]
        sol = solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        return np.array(sol["x"]).ravel(), float(sol["f"]), stats

    def resolve_from(self, objective, w0, x0, target):
        """IPOPT on the final stage of `objective`, started at `w0` and barely moved off it.

        IPOPT's default start pushes variables 1% of their range off active bounds, which
        can carry a bang-bang solution into another basin; with a tiny push and barrier
        parameter, a local optimum stays put and a point short of one moves away.
        """
        name = "qoc" if objective == "qoc" else "toc2"
        if name not in self._restart:
            options = dict(IPOPT_OPTIONS, **{"ipopt.bound_push": 1e-10, "ipopt.bound_frac": 1e-10,
                                             "ipopt.mu_init": 1e-7})
            self._restart[name] = ca.nlpsol(f"hs_{name}_restart", "ipopt", self._nlp[name], options)
        solver = self._restart[name]
        sol = solver(x0=w0, p=np.concatenate([x0, target]), lbx=self.lbw, ubx=self.ubw,
                     lbg=0.0, ubg=0.0)
        stats, cost = solver.stats(), float(sol["f"])
        status = stats["return_status"]
        return {"status": "converged" if status == "Solve_Succeeded" else status, "J": cost,
                "iterations": stats["iter_count"]}

    def solve(self, objective, x0, target, guess="distance", continuation="paper"):
        """TOC's continuation: "paper" (stage 1 J = T) or "smoothed" (stage 1 the regularised
        J plus TOC_SMOOTHING int F^2, as the worker's)."""
        p = np.concatenate([x0, target])
        w0 = self.initial_guess(x0, target, guess)
        stage1 = "toc1" if continuation == "paper" else "toc1_smoothed"
        stages = ["qoc"] if objective == "qoc" else [stage1, "toc2"]
        total_s, iterations, stage_status = 0.0, 0, []
        w, stage_w = w0, []
        for name in stages:
            w, cost, stats = self._run(name, w, p)
            stage_w.append(w)
            total_s += stats["t_wall_total"]
            iterations += stats["iter_count"]
            stage_status.append(stats["return_status"])
        return {
            "status": "converged" if stage_status[-1] == "Solve_Succeeded" else stage_status[-1],
            "stages": stage_status,
            "J": cost,
            "T": float(w[-1]),
            "iterations": iterations,
            "solve_ms": 1e3 * total_s,
            "w": w,
            "w_stage1": stage_w[0],
        }


# ---------------------------------------------------------------- worker side


def find_worker(explicit):
    if explicit:
        path = Path(explicit)
        if not path.is_file():
            sys.exit(f"--worker: no such file {path}")
        return path
    root = Path(__file__).resolve().parent.parent
    for profile in ("release", "debug"):
        path = root / "target" / profile / "worker"
        if path.is_file():
            if profile == "debug":
                print(f"note: using the debug build {path}; its timings are not representative",
                      file=sys.stderr)
            return path
    sys.exit("no worker binary in target/release or target/debug; build it or pass --worker PATH")


def worker_sample(worker, n, seed):
    proc = subprocess.run(
        [str(worker), "sample", "--n", str(n), "--seed", str(seed)],
        capture_output=True, text=True,
    )
    if proc.returncode != 0:
        sys.exit(f"worker sample failed ({proc.returncode}):\n{proc.stderr}")
    try:
        cases = np.asarray(json.loads(proc.stdout), float)
    except (json.JSONDecodeError, ValueError) as e:
        sys.exit(f"worker sample: stdout is not a JSON list of states ({e}): {proc.stdout[:200]!r}")
    if cases.shape != (n, NX):
        sys.exit(f"worker sample: expected {n} states of {NX} values, got shape {cases.shape}")
    outside = ~np.all((cases >= STATE_SPACE_LOW) & (cases <= STATE_SPACE_HIGH), axis=1)
    if outside.any():
        sys.exit(f"worker sample: states outside Table 3: {cases[outside].tolist()}")
    return cases


def worker_solve(worker, objective, cases, nodes, target, qp="default"):
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(cases.tolist(), f)
        path = f.name
    try:
        proc = subprocess.run(
            [str(worker), "solve", "--objective", objective, "--cases", path, "--json",
             "--nodes", str(nodes), "--target", ",".join(repr(float(v)) for v in target),
             "--qp", qp],
            capture_output=True, text=True,
        )
    finally:
        os.unlink(path)
    if proc.returncode != 0:
        sys.exit(f"worker solve failed ({proc.returncode}):\n{proc.stderr}")
    try:
        rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    except json.JSONDecodeError as e:
        sys.exit(f"worker solve: a line of stdout is not JSON ({e})")
    if len(rows) != len(cases):
        sys.exit(f"worker solve: expected {len(cases)} JSON lines, got {len(rows)}")
    for i, (row, x0) in enumerate(zip(rows, cases)):
        missing = {"x0", "status", "J", "T", "iterations", "solve_ms", "x", "u"} - row.keys()
        if missing:
            sys.exit(f"worker solve: line {i} lacks fields {sorted(missing)}")
        if not np.allclose(row["x0"], x0, rtol=0, atol=1e-12):
            sys.exit(f"worker solve: line {i} has x0 {row['x0']}, expected {x0.tolist()} "
                     "(output not in input order?)")
    return rows


def worker_consistency(tr, objective, row, target):
    """Max collocation/boundary/time-grid defect of the worker's trajectory, and its J re-evaluated here."""
    if row["J"] is None or row["T"] is None:
        return math.nan, math.nan
    w = tr.pack(row["x"], row["u"], row["T"])
    g, j_qoc, j_toc = tr.evaluate(w, np.concatenate([row["x0"], target]))
    defect = float(np.max(np.abs(np.array(g))))
    # The time grid must be the uniform one of the transcription, t_j = j T / (2K - 2).
    grid = np.linspace(0.0, row["T"], tr.points)
    if len(row["t"]) != tr.points:
        raise ValueError(f"worker trajectory: expected {tr.points} times, got {len(row['t'])}")
    defect = max(defect, float(np.max(np.abs(np.asarray(row["t"], float) - grid))))
    return defect, float(j_qoc if objective == "qoc" else j_toc)


# ---------------------------------------------------------------- modes


def percentile(values, q):
    return float(np.percentile(values, q)) if values else math.nan


def fmt(v, spec):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-".rjust(int(spec.split(".")[0]))
    return format(v, spec)


def cmd_check_example(args):
    tr = Transcription(args.nodes)
    target = np.zeros(NX)
    qoc = tr.solve("qoc", np.array(EXAMPLE_X0), target)
    toc = tr.solve("toc", np.array(EXAMPLE_X0), target)
    print(f"example x0 = {EXAMPLE_X0}, target 0, K = {args.nodes}")
    print(f"QOC: status {qoc['status']}, J = {qoc['J']:.4f} (expected {EXAMPLE_QOC_J}), "
          f"T = {qoc['T']:.4f} s (expected {EXAMPLE_QOC_T}), {qoc['iterations']} iterations, "
          f"{qoc['solve_ms']:.1f} ms")
    print(f"TOC: status {toc['status']} (stages {toc['stages']}), J = {toc['J']:.4f}, "
          f"T = {toc['T']:.4f} s (expected {EXAMPLE_TOC_T}), {toc['iterations']} iterations, "
          f"{toc['solve_ms']:.1f} ms")
    ok = (
        qoc["status"] == "converged" and toc["status"] == "converged"
        and abs(qoc["J"] - EXAMPLE_QOC_J) <= 1e-3 * EXAMPLE_QOC_J
        and abs(qoc["T"] - EXAMPLE_QOC_T) <= 1e-3
        and abs(toc["T"] - EXAMPLE_TOC_T) <= 1e-3
    )
    if args.fatrop == "on":
        peer = fatrop_transcription(tr, args)
        for name, objective, expected_t in (("QOC", "qoc", EXAMPLE_QOC_T), ("TOC", "toc", EXAMPLE_TOC_T)):
            for continuation in CONTINUATIONS if objective == "toc" else ["paper"]:
                r = peer.solve(objective, np.array(EXAMPLE_X0), target, continuation=continuation)
                reference = qoc if objective == "qoc" else toc
                print(f"FATROP {name}" + (f" ({continuation})" if objective == "toc" else "")
                      + f": status {r['status']} (stages {r['stages']}), J = {r['J']:.5f} "
                      f"(IPOPT {reference['J']:.5f}), T = {r['T']:.5f} s (expected {expected_t}), "
                      f"{r['iterations']} iterations, {r['solve_ms']:.1f} ms; lifting "
                      f"{peer.lifting}, jit {args.fatrop_jit}")
                ok = (ok and r["status"] == "converged"
                      and abs(r["J"] - reference["J"]) <= 1e-6 * abs(reference["J"])
                      and abs(r["T"] - expected_t) <= 1e-3)
    if args.nodes == 30:
        print("matches the reference optimum" if ok else "DOES NOT match the reference optimum")
        return 0 if ok else 1
    return 0


def cmd_crosscheck(args):
    worker = find_worker(args.worker)
    tr = Transcription(args.nodes)
    target = np.asarray(args.target, float)
    cases = worker_sample(worker, args.n, args.seed)
    rows = worker_solve(worker, args.objective, cases, args.nodes, target)

    print(f"crosscheck {args.objective}: n = {args.n}, seed = {args.seed}, K = {args.nodes}, "
          f"worker {worker}")
    print("dJ/J = (J worker - J ipopt) / J ipopt, dT = T worker - T ipopt (s); defect w = max collocation, "
          "boundary and time-grid residual of the worker's trajectory in this transcription;\n"
          "restart = IPOPT started at the worker's converged solution: 'stays' if it converges with "
          f"|dJ|/J <= {RESTART_TOL:g}, else the J it moves to")
    print(f"{'case':>4} {'x0 [x, vx, z, vz, theta]':>38} | {'J worker':>10} {'J ipopt':>10} "
          f"{'dJ/J':>9} | {'T worker':>8} {'T ipopt':>8} {'dT':>9} | {'status worker':>16} "
          f"{'status ipopt':>16} | {'defect w':>8} {'J re-eval':>9} {'restart':>9}")
    rel_dj, abs_dt, both, different, reeval_err, defects = [], [], 0, [], [], []
    restarted, stayed, refs = 0, 0, []
    for i, (x0, row) in enumerate(zip(cases, rows)):
        ref = tr.solve(args.objective, x0, target)
        refs.append(ref)
        defect, j_re = worker_consistency(tr, args.objective, row, target)
        w_ok = row["status"] == "converged"
        r_ok = ref["status"] == "converged"
        dj = dt = math.nan
        restart = None
        if w_ok:
            # A genuine local optimum keeps IPOPT where it starts; a point short of one does not.
            restart = tr.resolve_from(args.objective, tr.pack(row["x"], row["u"], row["T"]), x0, target)
            restart["stays"] = (restart["status"] == "converged"
                                and abs(restart["J"] - row["J"]) <= RESTART_TOL * abs(row["J"]))
            restarted += 1
            stayed += restart["stays"]
        if row["J"] is not None and row["T"] is not None:
            dj = (row["J"] - ref["J"]) / abs(ref["J"])
            dt = row["T"] - ref["T"]
        if w_ok and r_ok:
            both += 1
            rel_dj.append(abs(dj))
            abs_dt.append(abs(dt))
            defects.append(defect)
            reeval_err.append(abs(j_re - row["J"]) / abs(row["J"]))
            if abs(dj) > args.optimum_tol:
                different.append((i, row["J"], ref["J"], restart))
        x0s = "[" + ", ".join(f"{v:6.2f}" for v in x0) + "]"
        print(f"{i:>4} {x0s:>38} | {fmt(row['J'], '10.4f')} {ref['J']:10.4f} {fmt(dj, '9.1e')} | "
              f"{fmt(row['T'], '8.4f')} {ref['T']:8.4f} {fmt(dt, '9.1e')} | {row['status']:>16} "
              f"{ref['status']:>16} | {fmt(defect, '8.1e')} {fmt(j_re, '9.4f')} "
              f"{'-' if restart is None else 'stays' if restart['stays'] else format(restart['J'], '.4f'):>9}")

    w_conv = sum(r["status"] == "converged" for r in rows)
    print()
    print(f"summary {args.objective}: worker converged {w_conv}/{args.n}, both converged {both}/{args.n}")
    if both:
        print(f"  |dJ|/J over both-converged: max {max(rel_dj):.3e}, median {statistics.median(rel_dj):.3e}")
        print(f"  |dT| (s) over both-converged: max {max(abs_dt):.3e}, median {statistics.median(abs_dt):.3e}")
        print(f"  worker trajectory in this transcription: max defect {max(defects):.3e}, "
              f"max |J reported - J re-evaluated|/J {max(reeval_err):.3e}")
    print(f"  worker solutions IPOPT stays at when restarted there: {stayed}/{restarted}")
    if args.dump:
        # For the reverse restart (the worker started at IPOPT's solution): sqp_lab's LAB_STARTS.
        with open(args.dump, "w") as f:
            json.dump([{"x0": x0.tolist(), "w": ref["w"].tolist(), "J": ref["J"],
                        "w_stage1": ref["w_stage1"].tolist(),
                        "J_worker": row["J"]} for x0, row, ref in zip(cases, rows, refs)], f)
    print(f"  different local optima (|dJ|/J > {args.optimum_tol:g}): {len(different)}"
          + "".join(f"\n    case {i}: J worker {a:.6f}, J ipopt {b:.6f} "
                    f"({'worker lower' if a < b else 'ipopt lower'}); IPOPT restarted at the worker's: "
                    f"{c['status']}, J {c['J']:.6f}, {c['iterations']} iterations"
                    for i, a, b, c in different))
    return 0


def timing_line(name, times, converged, n):
    return (f"{name:<8} converged {converged:>4}/{n} ({100 * converged / n:5.1f}%)  "
            f"median {statistics.median(times):8.2f} ms  p90 {percentile(times, 90):8.2f} ms  "
            f"max {max(times):8.2f} ms")


# The starts IPOPT is given in bench: the straight line with the distance-based final time
# and with a fixed 3 s (issue 14: about 15 instead of 43 iterations on QOC), and the worker's
# own first guess, the flat outputs' path (issue 26).
GUESSES = ("distance", "fixed-3s", "flat")


# TOC's continuations IPOPT is given in bench: the paper's (stage 1 J = T) and the worker's
# smoothed stage 1, which takes IPOPT about a third of the time on TOC (issue 14, fifth pass).
CONTINUATIONS = ("paper", "smoothed")


def ipopt_best(tr, objective, x0, target, guess, continuation="best"):
    """IPOPT (or FATROP: `tr` may be a fatrop_reference.FatropTranscription) from the guess
    named, or with --guess best from each, and on TOC with the continuation named or with
    best both, keeping the fastest run among the converged ones (the peer at its best, case
    by case)."""
    names = list(GUESSES) if guess == "best" else [guess]
    if objective == "qoc":
        continuations = ["paper"]
    else:
        continuations = list(CONTINUATIONS) if continuation == "best" else [continuation]
    runs = [dict(tr.solve(objective, x0, target, name, cont), guess=name,
                 continuation=cont)
            for name in names for cont in continuations]
    converged = [r for r in runs if r["status"] == "converged"]
    fastest = min(converged or runs, key=lambda r: r["solve_ms"])
    # The lowest J any of its runs reached: on TOC the continuations end in different local
    # optima, and issue 26 measures the worker against the better one.
    straight = [r for r in converged if r["guess"] != "flat"]
    return dict(fastest, lowest_J=min((r["J"] for r in converged), default=None), runs=len(runs),
                straight_ms=min((r["solve_ms"] for r in straight), default=None))


def lowest_line(name, results, refs, against):
    """J of `results` against the lowest J of `against`'s runs, case by case."""
    pairs = [(a["J"], b["lowest_J"]) for a, b in zip(results, refs)
             if a["status"] == "converged" and b.get("lowest_J") is not None]
    if not pairs:
        return f"J against {against}'s lowest ({name}): none"
    rel = [(a - b) / abs(b) for a, b in pairs]
    runs = max(r["runs"] for r in refs)
    return (f"J against {against}'s lowest over its {runs} runs per case ({name}, {len(pairs)}): "
            f"no worse (dJ/J <= 1e-6) {sum(d <= 1e-6 for d in rel)}/{len(pairs)} "
            f"({100 * sum(d <= 1e-6 for d in rel) / len(pairs):.1f}%), lower (dJ/J < -1e-6) "
            f"{sum(d < -1e-6 for d in rel)}; dJ/J max {max(rel):.2e}")


def fatrop_transcription(tr, args):
    """FATROP's stage form of `tr` as --fatrop-* name it (tests/fatrop_reference.py)."""
    import fatrop_reference  # noqa: PLC0415 (imports this module: load it only when needed)

    jit = args.fatrop_jit != "off"
    options = {} if args.fatrop_mu_init is None else {"mu_init": args.fatrop_mu_init}
    return fatrop_reference.FatropTranscription(
        tr, args.fatrop_lifting, bounds=fatrop_reference.BEST_BOUNDS, fatrop=options, jit=jit,
        jit_flags=args.fatrop_jit.split() if jit else ())


def summary_line(name, results, n):
    """One solver's row of bench's side-by-side table."""
    ms = [float(r["solve_ms"]) for r in results]
    it = [r["iterations"] for r in results]
    conv = sum(r["status"] == "converged" for r in results)
    return (f"  {name:<8} {conv:>5}/{n:<5} {statistics.median(ms):9.2f} {statistics.mean(ms):9.2f} "
            f"{percentile(ms, 99):9.2f} {max(ms):9.2f} {statistics.median(it):8.1f} "
            f"{statistics.mean(it):8.1f}")


def j_agreement(name, results, refs, against, tr=None, target=None):
    """J of `results` against `refs` over the cases both converge on, as the worker's line."""
    both = [(a, b) for a, b in zip(results, refs)
            if a["status"] == "converged" and b["status"] == "converged"]
    if not both:
        return f"J over both-converged ({name} vs {against}): none"
    rel = [(a["J"] - b["J"]) / abs(b["J"]) for a, b in both]
    rel_t = [abs(a["T"] - b["T"]) / abs(b["T"]) for a, b in both]
    line = (f"J over both-converged ({name} vs {against}, {len(both)}): no worse than {against} "
            f"(dJ/J <= 1e-6) {sum(d <= 1e-6 for d in rel)}/{len(both)} "
            f"({100 * sum(d <= 1e-6 for d in rel) / len(both):.1f}%), "
            f"|dJ|/J <= 1e-6 {sum(abs(d) <= 1e-6 for d in rel)}/{len(both)}, "
            f"|dT|/T <= 1e-6 {sum(d <= 1e-6 for d in rel_t)}/{len(both)}; "
            f"dJ/J min {min(rel):.2e} max {max(rel):.2e}")
    if tr is not None:
        # The FATROP solution mapped back onto this NLP's decision vector, checked here.
        defect = max(float(np.max(np.abs(np.array(
            tr.evaluate(a["w"], np.concatenate([a["x0"], target]))[0])))) for a, _ in both)
        line += f"; max collocation defect {defect:.1e}"
    return line


def cmd_bench(args):
    worker = find_worker(args.worker)
    tr = Transcription(args.nodes)
    target = np.asarray(args.target, float)
    cases = worker_sample(worker, args.n, args.seed)
    peer = fatrop_transcription(tr, args) if args.fatrop == "on" else None
    if peer is not None:
        # Build (and jit-compile) FATROP's solvers before the timed alternation.
        for name in (["qoc"] if args.objective == "qoc" else
                     ["toc1", "toc1_smoothed", "toc2"]):
            peer.solver(name)
    # Alternate chunks between the solvers so that load from other processes on
    # this shared machine falls on all sides alike.
    rows, refs, compared, fatrops = [], [], [], []
    for start in range(0, args.n, args.chunk):
        chunk = cases[start : start + args.chunk]
        rows += worker_solve(worker, args.objective, chunk, args.nodes, target, args.qp)
        if args.compare:
            compared += worker_solve(find_worker(args.compare), args.objective, chunk, args.nodes,
                                     target, args.qp)
        refs += [ipopt_best(tr, args.objective, x0, target, args.guess, args.continuation)
                 for x0 in chunk]
        if peer is not None:
            fatrops += [dict(ipopt_best(peer, args.objective, x0, target, args.guess,
                                        args.continuation), x0=x0) for x0 in chunk]

    w_ms = [float(r["solve_ms"]) for r in rows]
    r_ms = [r["solve_ms"] for r in refs]
    w_conv = sum(r["status"] == "converged" for r in rows)
    r_conv = sum(r["status"] == "converged" for r in refs)
    print(f"bench {args.objective}: n = {args.n}, seed = {args.seed}, K = {args.nodes}, "
          f"one thread each, alternating in chunks of {args.chunk}, worker {worker} --qp {args.qp}")
    chosen = {name: sum(r["guess"] == name for r in refs) for name in GUESSES}
    print(f"IPOPT's guess: {args.guess} (" + ", ".join(f"{k} {v}" for k, v in chosen.items()) + ")")
    if args.objective == "toc":
        used = {name: sum(r["continuation"] == name for r in refs) for name in CONTINUATIONS}
        print(f"IPOPT's TOC continuation: {args.continuation} ("
              + ", ".join(f"{k} {v}" for k, v in used.items()) + ")")
    print(timing_line("worker", w_ms, w_conv, args.n))
    if all("attempts" in r for r in rows):
        first = sum(r["status"] == "converged" and r["attempts"] == 1 for r in rows)
        print(f"         converged on the first try {first}/{args.n} ({100 * first / args.n:.1f}%)")
    print(timing_line("ipopt", r_ms, r_conv, args.n))
    print(f"time ratio worker/ipopt: median {statistics.median(w_ms) / statistics.median(r_ms):.3f} "
          f"(target <= 0.333), p90 {percentile(w_ms, 90) / percentile(r_ms, 90):.3f}")
    straight = [r["straight_ms"] for r in refs if r.get("straight_ms") is not None]
    if args.guess == "best" and straight:
        # IPOPT as issue 26's targets first measured it: its faster straight-line start alone.
        print(f"ipopt from the straight line only (its faster of distance and fixed-3s, "
              f"{len(straight)} converged): median {statistics.median(straight):.2f} ms, "
              f"mean {statistics.mean(straight):.2f} ms; worker/ipopt median "
              f"{statistics.median(w_ms) / statistics.median(straight):.3f}")
    if args.compare:
        # A second worker binary (an older build, say) timed in the same alternation: ratios of
        # two builds are comparable only inside one run on a loaded machine.
        c_ms = [float(r["solve_ms"]) for r in compared]
        c_conv = sum(r["status"] == "converged" for r in compared)
        print(timing_line("compare", c_ms, c_conv, args.n) + f"  ({args.compare})")
        if all("attempts" in r for r in compared):
            first = sum(r["status"] == "converged" and r["attempts"] == 1 for r in compared)
            print(f"         converged on the first try {first}/{args.n} ({100 * first / args.n:.1f}%)")
        print(f"time ratio compare/ipopt: median {statistics.median(c_ms) / statistics.median(r_ms):.3f}")
    r_it = [r["iterations"] for r in refs]
    for name, results in (("worker", rows), ("compare", compared)):
        if not results:
            continue
        w_it = [r["iterations"] for r in results]
        print(f"iterations ({name}, NLP iterations of all stages and rungs | ipopt, all stages): "
              f"mean {statistics.mean(w_it):.1f} | {statistics.mean(r_it):.1f}, "
              f"median {statistics.median(w_it):.1f} | {statistics.median(r_it):.1f}")
        both = [(w, r) for w, r in zip(results, refs)
                if w["status"] == "converged" and r["status"] == "converged"]
        if both:
            rel = [(w["J"] - r["J"]) / abs(r["J"]) for w, r in both]
            rel_t = [abs(w["T"] - r["T"]) / abs(r["T"]) for w, r in both]
            defect = max(worker_consistency(tr, args.objective, w, target)[0] for w, _ in both)
            print(f"J over both-converged ({name}, {len(both)}): no worse than ipopt (dJ/J <= 1e-6) "
                  f"{sum(d <= 1e-6 for d in rel)}/{len(both)} "
                  f"({100 * sum(d <= 1e-6 for d in rel) / len(both):.1f}%), "
                  f"|dJ|/J <= 1e-6 {sum(abs(d) <= 1e-6 for d in rel)}/{len(both)}, "
                  f"|dT|/T <= 1e-6 {sum(d <= 1e-6 for d in rel_t)}/{len(both)}; "
                  f"dJ/J min {min(rel):.2e} max {max(rel):.2e}; max collocation defect {defect:.1e}")
        print(lowest_line(name, results, refs, "ipopt"))
    if peer is not None:
        f_ms = [r["solve_ms"] for r in fatrops]
        f_conv = sum(r["status"] == "converged" for r in fatrops)
        print(f"FATROP: lifting {peer.lifting}, bounds {'+'.join(peer.bounds) or 'once'}, "
              f"jit {args.fatrop_jit}, options {peer.options['fatrop']}; built in "
              f"{peer.build_s:.1f} s (excluded); time = CasADi t_wall_total, as IPOPT's")
        chosen = {name: sum(r["guess"] == name for r in fatrops) for name in GUESSES}
        print(f"FATROP's guess: {args.guess} ("
              + ", ".join(f"{k} {v}" for k, v in chosen.items()) + ")"
              + ("" if args.objective == "qoc" else
                 f"; continuation: {args.continuation} (" + ", ".join(
                     f"{k} {sum(r['continuation'] == k for r in fatrops)}"
                     for k in CONTINUATIONS) + ")"))
        print(timing_line("fatrop", f_ms, f_conv, args.n))
        print(f"time ratio worker/fatrop: median "
              f"{statistics.median(w_ms) / statistics.median(f_ms):.3f} (target <= 0.5), "
              f"mean {statistics.mean(w_ms) / statistics.mean(f_ms):.3f}; "
              f"fatrop/ipopt: median {statistics.median(f_ms) / statistics.median(r_ms):.3f}")
        own = [r["fatrop_ms"] for r in fatrops]
        print(f"FATROP's own time_total (without the interface's per-call solver set-up): "
              f"median {statistics.median(own):.2f} ms, mean {statistics.mean(own):.2f} ms")
        f_it = [r["iterations"] for r in fatrops]
        print(f"iterations (fatrop, all stages): mean {statistics.mean(f_it):.1f}, "
              f"median {statistics.median(f_it):.1f}")
        print(j_agreement("fatrop", fatrops, refs, "ipopt", tr, target))
        print(j_agreement("worker", rows, fatrops, "fatrop"))
        print(lowest_line("worker", rows, fatrops, "fatrop"))
    print(f"side by side (ms; iterations of all stages; n = {args.n}):")
    print(f"  {'solver':<8} {'converged':>11} {'median':>9} {'mean':>9} {'p99':>9} {'max':>9} "
          f"{'it med':>8} {'it mean':>8}")
    for name, results in (("worker", rows), ("compare", compared), ("ipopt", refs),
                          ("fatrop", fatrops)):
        if results:
            print(summary_line(name, results, args.n))
    for name, results in (("worker", rows), ("compare", compared), ("ipopt", refs),
                          ("fatrop", fatrops)):
        for i, r in enumerate(results):
            if r["status"] != "converged":
                print(f"  not converged, {name}: case {i} x0 {np.round(cases[i], 4).tolist()} "
                      f"status {r['status']}" + (f" stages {r['stages']}" if "stages" in r else ""))
    return 0


def cmd_reference(args):
    """IPOPT at its best for each sampled case, written as JSON for worker/examples/sqp_lab.rs
    (LAB_REFERENCE), which compares its own J case by case without running IPOPT again."""
    worker = find_worker(args.worker)
    tr = Transcription(args.nodes)
    target = np.asarray(args.target, float)
    cases = worker_sample(worker, args.n, args.seed)
    refs = [ipopt_best(tr, args.objective, x0, target, args.guess, args.continuation)
            for x0 in cases]
    with open(args.out, "w") as f:
        json.dump([{"x0": x0.tolist(), "J": r["J"], "T": r["T"], "status": r["status"],
                    "lowest_J": r["lowest_J"]}
                   for x0, r in zip(cases, refs)], f)
    converged = sum(r["status"] == "converged" for r in refs)
    print(f"reference {args.objective}: n = {args.n}, seed = {args.seed}, IPOPT converged "
          f"{converged}/{args.n}, written to {args.out}")
    return 0


def parse_state(text):
    values = [float(v) for v in text.split(",")]
    if len(values) != NX:
        raise argparse.ArgumentTypeError(f"expected {NX} comma-separated values, got {len(values)}")
    return values


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)

    def common(p, with_worker):
        p.add_argument("--nodes", type=int, default=30, help="Hermite-Simpson nodes K (default 30)")
        if with_worker:
            p.add_argument("--n", type=int, required=True, help="number of sampled cases")
            p.add_argument("--seed", type=int, required=True, help="seed for `worker sample`")
            p.add_argument("--objective", choices=["qoc", "toc"], required=True)
            p.add_argument("--target", type=parse_state, default=[0.0] * NX,
                           help="target state x,vx,z,vz,theta (default 0), passed to the worker too")
            p.add_argument("--worker", help="path to the worker binary")

    example = sub.add_parser("check-example", help="solve the paper's example")
    common(example, False)
    cc = sub.add_parser("crosscheck", help="compare J and T with `worker solve` case by case")
    common(cc, True)
    cc.add_argument("--optimum-tol", type=float, default=1e-4,
                    help="|dJ|/J above which two converged solutions count as different local optima")
    cc.add_argument("--dump", help="write each case's x0, IPOPT's solution w and J and its stage-1 "
                                   "solution w_stage1 to this JSON file (worker/examples/sqp_lab.rs "
                                   "LAB_STARTS restarts the worker there)")
    bench = sub.add_parser("bench", help="time IPOPT and `worker solve` on the same cases")
    reference = sub.add_parser("reference", help="write IPOPT's J and T of each sampled case "
                                                 "for sqp_lab's LAB_REFERENCE")
    for p in (bench, reference):
        common(p, True)
        p.add_argument("--guess", choices=["best", *GUESSES], default="best",
                       help="IPOPT's start: the straight line with the distance-based T or a "
                            "fixed 3 s, the worker's flat-output guess, or best (all three, "
                            "keeping the fastest converged run case by case; default)")
        p.add_argument("--continuation", choices=["best", *CONTINUATIONS], default="best",
                       help="TOC's continuation for IPOPT: paper (stage 1 J = T), smoothed (the "
                            "worker's stage 1), or best: both, the faster run case by case "
                            "(default)")
    reference.add_argument("--out", required=True, help="the JSON file to write")
    bench.add_argument("--chunk", type=int, default=10,
                       help="cases per alternation between worker and IPOPT (default 10)")
    bench.add_argument("--qp", choices=["default", "structured", "clarabel"], default="default",
                       help="the worker's QP backend (default: the worker's own per objective)")
    bench.add_argument("--compare", help="a second worker binary, timed in the same alternation")
    def fatrop_options(p, jit):
        p.add_argument("--fatrop", choices=["on", "off"], default="on",
                       help="FATROP as a peer (default on)")
        p.add_argument("--fatrop-lifting", choices=["separated", "explicit", "condensed"],
                       default="separated",
                       help="FATROP's stage form (tests/fatrop_reference.py; default separated)")
        p.add_argument("--fatrop-jit", default=jit,
                       help="gcc flags for FATROP's jit-compiled NLP functions, or off for "
                            f"CasADi's virtual machine (default {jit})")
        p.add_argument("--fatrop-mu-init", type=float, default=None,
                       help="FATROP's initial barrier parameter (default FATROP's, 0.1)")

    fatrop_options(bench, "-O1")
    fatrop_options(example, "off")
    args = parser.parse_args()
    if getattr(args, "n", 1) < 1:
        parser.error(f"--n: must be at least 1, got {args.n}")
    if getattr(args, "chunk", 1) < 1:
        parser.error(f"--chunk: must be at least 1, got {args.chunk}")
    modes = {"check-example": cmd_check_example, "crosscheck": cmd_crosscheck, "bench": cmd_bench,
             "reference": cmd_reference}
    return modes[args.mode](args)


if __name__ == "__main__":
    sys.exit(main())
