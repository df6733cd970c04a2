#!/usr/bin/env python3
"""IPOPT on the same Hermite-Simpson NLP as `worker solve --problem NAME`, for every
registered problem but the quadcopter (whose reference, with its TOC continuation, is
tests/ipopt_reference.py): the dynamics written afresh in CasADi from the sources
(safe-control-gym's models, docs/gcimopt-sources.md), the bounds, weights, nodes and
final-time bounds read from `worker problems --json`, so a mismatch in either shows as a
different J. Not part of CI; set up as tests/ipopt_reference.py says.

    tests/.venv/bin/python tests/ipopt_problems.py bench --problem cartpole --n 1000 --seed 0

bench draws the tasks with `worker sample --problem`, solves them in chunks alternating
between `worker solve --json` (one thread) and IPOPT, so that load from other processes falls
on both alike, and prints both medians, their ratio, convergence and the J agreement.
IPOPT at its best (MUMPS, exact Hessian, tol 1e-8, one thread) gets every start the worker
may use, case by case, and counts the fastest converged one: the straight line with the
worker's control (hover for the quadrotors) and with GCImOpt's u = 0 clipped into the box, at
T = the middle of the final-time bounds (GCImOpt's guess) and at the worker's own guess where
it differs (3 s towards an upright pole, 2.2 s towards a hanging one, 2 s and 1.5 s for the
quadrotors), and for the cart-pole each also through the hanging pole; for the planar
quadrotor also the worker's own first guess, its flat path at the least clipped T
(planar_flat_guess, written afresh). The worker's time is
its solve_ms (every guess and rung it tried); IPOPT's is t_wall_total of the converged run it
is credited with, and its J that of the same run; the report also sets the worker's J
against the lowest J that any of IPOPT's starts reached.
"""

import os

os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from ipopt_reference import IPOPT_OPTIONS, find_worker, hermite_cubic, neighbour_slopes  # noqa: E402


def cartpole(s, u):
    """safe-control-gym cartpole.py l.399-414, GCImOpt's parameters (g 9.8, l 0.5, m 0.1,
    M 1.0)."""
    g, l, m, big_m = 9.8, 0.5, 0.1, 1.0
    _, x_dot, theta, theta_dot = ca.vertsplit(s)
    total = m + big_m
    temp = (u[0] + m * l * theta_dot**2 * ca.sin(theta)) / total
    theta_ddot = (g * ca.sin(theta) - ca.cos(theta) * temp) / (
        l * (4.0 / 3.0 - m * ca.cos(theta) ** 2 / total)
    )
    x_ddot = temp - m * l * theta_ddot * ca.cos(theta) / total
    return ca.vertcat(x_dot, x_ddot, theta_dot, theta_ddot)


# Crazyflie cf2x (safe-control-gym quadrotor.py, cf2x.urdf).
CF_MASS, CF_G, CF_ARM = 0.027, 9.8, 0.0397
CF_IXX, CF_IYY, CF_IZZ = 1.4e-5, 1.4e-5, 2.17e-5
CF_GAMMA = 7.94e-12 / 3.16e-10


def planar_quadrotor(s, u):
    _, x_dot, _, z_dot, theta, theta_dot = ca.vertsplit(s)
    t1, t2 = ca.vertsplit(u)
    a = (t1 + t2) / CF_MASS
    return ca.vertcat(
        x_dot, ca.sin(theta) * a, z_dot, ca.cos(theta) * a - CF_G, theta_dot,
        CF_ARM * (t2 - t1) / (CF_IYY * math.sqrt(2.0)),
    )


def quadrotor3d(s, u):
    _, xd, _, yd, _, zd, phi, theta, psi, p, q, r = ca.vertsplit(s)
    f1, f2, f3, f4 = ca.vertsplit(u)
    a = (f1 + f2 + f3 + f4) / CF_MASS
    sf, cf, st, ct, sp, cp = ca.sin(phi), ca.cos(phi), ca.sin(theta), ca.cos(theta), ca.sin(psi), ca.cos(psi)
    arm = CF_ARM / math.sqrt(2.0)
    tau = [(f1 + f2 - f3 - f4) * arm, (-f1 + f2 + f3 - f4) * arm, (-f1 + f2 - f3 + f4) * CF_GAMMA]
    return ca.vertcat(
        xd, (cp * st * cf + sp * sf) * a,
        yd, (sp * st * cf - cp * sf) * a,
        zd, ct * cf * a - CF_G,
        p + (q * sf + r * cf) * st / ct, q * cf - r * sf, (q * sf + r * cf) / ct,
        (tau[0] - q * r * (CF_IZZ - CF_IYY)) / CF_IXX,
        (tau[1] - p * r * (CF_IXX - CF_IZZ)) / CF_IYY,
        (tau[2] - p * q * (CF_IYY - CF_IXX)) / CF_IZZ,
    )


DYNAMICS = {"cartpole": cartpole, "planar-quadrotor": planar_quadrotor, "quadrotor3d": quadrotor3d}
HOVER = {"planar-quadrotor": CF_MASS * CF_G / 2, "quadrotor3d": CF_MASS * CF_G / 4}
# The worker's own final-time guesses where they are not the middle of the bounds (s).
# The worker's time guesses (`Problem::time_guess`), s: the cart-pole's by the goal's kind.
TIME_GUESS = {
    "cartpole": lambda goal: 3.0 if goal[2] == 0.0 else 2.2,
    "planar-quadrotor": lambda goal: 2.0,
    "quadrotor3d": lambda goal: 1.5,
}


def bound(v, default):
    return default if v is None else v


def planar_flat_guess(x0, goal, times, thrust_bounds, rate_bound):
    """The worker's first guess for the planar quadrotor (PlanarQuadrotor::flat_guess), written
    afresh: the position (x, z) as the cubic from x0's position and velocity to the goal's over
    T = times[-1]; the total thrust and pitch its acceleration needs; the pitch bent by
    (1 - s)^2 and s^2 terms onto x0's and the goal's; its rate (ends: x0's and the goal's) and
    the rate's slope by neighbouring times, the two thrusts split so that their difference
    gives that angular acceleration; each clipped to its bounds. (states, controls)."""
    big_t = times[-1]
    s = times / big_t
    x, vx, ax = hermite_cubic(s, big_t, x0[0], x0[1], goal[0], goal[1])
    z, vz, az = hermite_cubic(s, big_t, x0[2], x0[3], goal[2], goal[3])
    thrust, pitch = CF_MASS * np.hypot(ax, az + CF_G), np.arctan2(ax, az + CF_G)
    theta = np.clip(pitch + ((x0[4] - pitch[0]) * (1 - s) ** 2 + (goal[4] - pitch[-1]) * s**2),
                    -math.pi, math.pi)
    rate = np.clip(neighbour_slopes(theta, times), -rate_bound, rate_bound)
    rate[0], rate[-1] = x0[5], goal[5]
    difference = neighbour_slopes(rate, times) * CF_IYY * math.sqrt(2.0) / CF_ARM
    low, high = thrust_bounds
    controls = np.column_stack([np.clip((thrust - difference) / 2, low, high),
                                np.clip((thrust + difference) / 2, low, high)])
    return np.column_stack([x, vx, z, vz, theta, rate]), controls


# The final times the worker tries its planar flat guess at (Problem::shaped_guess_times).
PLANAR_FLAT_TIMES = [1.0 + 0.25 * k for k in range(13)]


class Transcription:
    """Hermite-Simpson, separated form, as worker::transcription: p = [x0, goal]."""

    def __init__(self, spec, nodes):
        self.spec = spec
        self.nx, self.nu = len(spec["states"]), len(spec["controls"])
        self.nodes, self.points = nodes, 2 * nodes - 1
        nxu = self.nx + self.nu
        self.nw = nxu * self.points + 1
        objective = spec["objectives"][0]
        w = ca.SX.sym("w", self.nw)
        p = ca.SX.sym("p", 2 * self.nx)
        big_t = w[-1]
        h = big_t / (nodes - 1)
        xs = [w[nxu * j: nxu * j + self.nx] for j in range(self.points)]
        us = [w[nxu * j + self.nx: nxu * (j + 1)] for j in range(self.points)]
        f = [DYNAMICS[spec["name"]](x, u) for x, u in zip(xs, us)]
        g = [xs[0] - p[: self.nx]]
        for k in range(nodes - 1):
            a, m, b = 2 * k, 2 * k + 1, 2 * k + 2
            g.append(xs[m] - (xs[a] + xs[b]) / 2 - h / 8 * (f[a] - f[b]))
            g.append(xs[b] - xs[a] - h / 6 * (f[a] + 4 * f[m] + f[b]))
        g.append(xs[-1] - p[self.nx:])
        weights, ref = objective["control_weights"], objective["control_reference"]
        running = [sum(wi * (u[i] - ref[i]) ** 2 for i, wi in enumerate(weights)) for u in us]
        cost = objective["time_weight"] * big_t + sum(
            h / 6 * (running[2 * k] + 4 * running[2 * k + 1] + running[2 * k + 2])
            for k in range(nodes - 1)
        )
        self.solver = ca.nlpsol("hs", "ipopt", {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)},
                                IPOPT_OPTIONS)
        self.constraints = ca.Function("g", [w, p], [ca.vertcat(*g)])
        variables = spec["states"] + spec["controls"]
        lower = [bound(v["lower"], -np.inf) for v in variables] * self.points
        upper = [bound(v["upper"], np.inf) for v in variables] * self.points
        t_bounds = objective["final_time"]
        self.lbw = np.array(lower + [t_bounds["min"]])
        self.ubw = np.array(upper + [t_bounds["max"]])
        self.t_guess = 0.5 * (t_bounds["min"] + t_bounds["max"])

    def guess(self, x0, goal, control, via=(), t0=None):
        corners = [np.asarray(x0)] + [np.asarray(v) for v in via] + [np.asarray(goal)]
        legs = len(corners) - 1
        w = np.empty(self.nw)
        nxu = self.nx + self.nu
        for j in range(self.points):
            s = legs * j / (self.points - 1)
            leg = min(int(s), legs - 1)
            w[nxu * j: nxu * j + self.nx] = corners[leg] + (s - leg) * (corners[leg + 1] - corners[leg])
            w[nxu * j + self.nx: nxu * (j + 1)] = control
        w[-1] = self.t_guess if t0 is None else t0
        return np.clip(w, self.lbw, self.ubw)

    def starts(self, x0, goal):
        """(label, w0) per start: the straight line or the hanging path, each at the middle of
        the T bounds and at the worker's guess, with each control."""
        name = self.spec["name"]
        lows = [c["lower"] for c in self.spec["controls"]]
        highs = [c["upper"] for c in self.spec["controls"]]
        zero = np.clip(np.zeros(self.nu), lows, highs)
        controls = [("u=0", zero)] + ([("hover", np.full(self.nu, HOVER[name]))] if name in HOVER else [])
        paths = [("straight", ())] + ([("hanging", [[0.5 * (x0[0] + goal[0]), 0.0, math.pi, 0.0]])]
                                      if name == "cartpole" else [])
        times = [("T mid", None)] + ([("T guess", TIME_GUESS[name](goal))] if name in TIME_GUESS else [])
        starts = [(f"{p}, {t}, {c}", self.guess(x0, goal, u, via, t0))
                  for c, u in controls for p, via in paths for t, t0 in times]
        if name == "planar-quadrotor":
            starts.append(("flat path, least clipped T", self.planar_flat(x0, goal)))
        return starts

    def planar_flat(self, x0, goal):
        """The worker's planar first guess: its flat path at each of PLANAR_FLAT_TIMES, the one
        whose constraints' 1-norm is least."""
        controls = self.spec["controls"]
        bounds = (controls[0]["lower"], controls[0]["upper"])
        rate_bound = self.spec["states"][5]["upper"]
        p = np.concatenate([x0, goal])
        best = None
        for t in PLANAR_FLAT_TIMES:
            states, us = planar_flat_guess(np.asarray(x0), np.asarray(goal),
                                           np.linspace(0.0, t, self.points), bounds, rate_bound)
            w = np.concatenate([np.hstack([states, us]).ravel(), [t]])
            violation = float(np.sum(np.abs(np.array(self.constraints(w, p)))))
            if best is None or violation < best[0]:
                best = (violation, w)
        return np.clip(best[1], self.lbw, self.ubw)

    def solve(self, x0, goal):
        """The fastest converged run over the starts (all failed: the last one's status), with
        the lowest J any converged start reached (`J_lowest`) and each start's J (`J_starts`,
        None where it failed)."""
        best, last, lowest, by_start = None, None, math.inf, {}
        for label, w0 in self.starts(x0, goal):
            sol = self.solver(x0=w0, p=np.concatenate([x0, goal]), lbx=self.lbw, ubx=self.ubw,
                              lbg=0.0, ubg=0.0)
            stats = self.solver.stats()
            run = {"status": stats["return_status"], "J": float(sol["f"]),
                   "T": float(np.array(sol["x"]).ravel()[-1]),
                   "ms": 1e3 * stats["t_wall_total"], "iterations": stats["iter_count"]}
            last = run
            by_start[label] = run["J"] if run["status"] == "Solve_Succeeded" else None
            if run["status"] == "Solve_Succeeded":
                lowest = min(lowest, run["J"])
                if best is None or run["ms"] < best["ms"]:
                    best = run
        return {**(best or last), "J_lowest": lowest, "J_starts": by_start}


def worker_json(worker, args):
    proc = subprocess.run([str(worker), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"worker {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc.stdout


def cmd_bench(args):
    worker = find_worker(args.worker)
    specs = {s["name"]: s for s in json.loads(worker_json(worker, ["problems", "--json"]))}
    if args.problem not in DYNAMICS:
        sys.exit(f"--problem: one of {', '.join(DYNAMICS)} (the quadcopter: tests/ipopt_reference.py)")
    spec = specs[args.problem]
    nodes = spec["objectives"][0]["nodes"]
    cases = json.loads(worker_json(worker, ["sample", "--problem", args.problem, "--n", str(args.n),
                                            "--seed", str(args.seed)]))["cases"]
    hs = Transcription(spec, nodes)
    ours, theirs = [], []
    for start in range(0, len(cases), args.chunk):
        chunk = cases[start: start + args.chunk]
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump({"problem": args.problem, "cases": chunk}, f)
        rows = [json.loads(line) for line in worker_json(
            worker, ["solve", "--problem", args.problem, "--cases", f.name, "--json"]).splitlines()]
        os.unlink(f.name)
        ours.extend(rows)
        theirs.extend(hs.solve(np.array(c["x0"]), np.array(c["target"])) for c in chunk)
        print(f"{len(ours)}/{len(cases)}", file=sys.stderr, flush=True)
    report(args, ours, theirs)


def report(args, ours, theirs):
    n = len(ours)
    ok_w = [r["status"] == "converged" for r in ours]
    ok_i = [r["status"] == "Solve_Succeeded" for r in theirs]
    med_w = statistics.median(r["solve_ms"] for r in ours)
    med_i = statistics.median(r["ms"] for r in theirs)
    mean_w = statistics.fmean(r["solve_ms"] for r in ours)
    mean_i = statistics.fmean(r["ms"] for r in theirs)
    both = [(k, w, i) for k, (w, i, a, b) in enumerate(zip(ours, theirs, ok_w, ok_i)) if a and b]
    worse = [(k, w["J"], i["J"]) for k, w, i in both if w["J"] > i["J"] * (1 + 1e-6) + 1e-9]
    lower = sum(w["J"] < i["J"] * (1 - 1e-6) for _, w, i in both)
    first = sum(r["attempts"] == 1 and r["status"] == "converged" for r in ours)
    print(f"problem {args.problem}  n {n}  seed {args.seed}  K {len(ours[0]['t']) // 2 + 1}")
    print(f"worker: first try {first}/{n}, after the ladder {sum(ok_w)}/{n}; median {med_w:.2f} ms, "
          f"mean {mean_w:.2f} ms")
    print(f"IPOPT:  converged {sum(ok_i)}/{n}; median {med_i:.2f} ms, mean {mean_i:.2f} ms")
    print(f"ratio of medians worker/IPOPT {med_w / med_i:.3f}, of means {mean_w / mean_i:.3f}")
    print(f"J no worse than IPOPT's (1e-6) on {len(both) - len(worse)}/{len(both)} converged by "
          f"both (lower on {lower})")
    for k, jw, ji in worse[:10]:
        print(f"  worse: case {k}: worker J {jw:.6f}, IPOPT J {ji:.6f}")
    worse_lowest = sum(w["J"] > i["J_lowest"] * (1 + 1e-6) + 1e-9 for _, w, i in both)
    print(f"J no worse than the lowest of IPOPT's starts (1e-6) on {len(both) - worse_lowest}/"
          f"{len(both)}")
    # Whether a worse J is the worker's path from a start or a start it did not try.
    for label in theirs[0]["J_starts"]:
        pairs = [(w["J"], i["J_starts"][label]) for w, i, a in zip(ours, theirs, ok_w)
                 if a and i["J_starts"].get(label) is not None]
        worse_s = sum(jw > js * (1 + 1e-6) + 1e-9 for jw, js in pairs)
        lower_s = sum(jw < js * (1 - 1e-6) for jw, js in pairs)
        print(f"  against IPOPT from {label}: converged {len(pairs)}, worker worse on {worse_s}, "
              f"the same on {len(pairs) - worse_s - lower_s}, lower on {lower_s}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    bench = sub.add_parser("bench", help="time IPOPT and `worker solve --problem` on the same tasks")
    bench.add_argument("--problem", required=True)
    bench.add_argument("--n", type=int, default=200)
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--chunk", type=int, default=25)
    bench.add_argument("--worker")
    args = parser.parse_args()
    if args.n < 1:
        sys.exit("--n: must be at least 1")
    cmd_bench(args)


if __name__ == "__main__":
    main()
