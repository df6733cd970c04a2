"""FATROP on the reference NLP of tests/ipopt_reference.py, in stage form (issue 26).

FATROP (CasADi 3.8.2's nlpsol plugin "fatrop", structure_detection "auto") needs an OCP:
decision variables ordered stage by stage, s_0, c_0, s_1, c_1, ..., s_N (state s_k,
control c_k), constraints ordered gap-closing rows s_{k+1} - F(s_k, c_k) = 0 first and then
stage k's path constraints, which may depend on s_k and c_k only. The Hermite-Simpson NLP
is brought into that form by a *lifting*: each interval [node k, node k+1] is one stage
whose state carries node k's point and T, and whose control carries what the interval's
defects need beyond it. The defects, the objectives and the dynamics are those of
ipopt_reference (hermite_simpson_defects, objectives, dynamics): one transcription, only
the variables are arranged differently. Liftings (state s_k = [x_k, u_k, T] in all of them):

  facts      control [x_m, u_m, x_{k+1}, u_{k+1}]; gap s_{k+1} = [x_{k+1}, u_{k+1}, T];
             path: both defects (10 equalities). Bounds on every copy (T at every stage,
             x_{k+1}, u_{k+1} in the control and again in the next state): the form of
             ../shared/FACTS.md.
  once       as facts, but each quantity bounded once: the state's copy of x_k, u_k and
             T at stage 0 only (the copies are tied by equalities, so duplicate active
             bounds only make the active set degenerate).
  explicit   control [x_m, u_m, u_{k+1}]; the Simpson defect plus 4/3 of the Hermite one
             is linear in x_{k+1}, which gives the explicit step
             x_{k+1} = 5 x_k - 4 x_m + h (f_k + 2 f_m) as the gap-closing constraint;
             path: the Hermite defect with that x_{k+1} (5 equalities). The same feasible
             set and optimum with 9 instead of 14 controls and 5 instead of 10 path rows.
  condensed  control [u_m, x_{k+1}, u_{k+1}]; x_m eliminated by the Hermite defect
             (x_m = (x_k + x_{k+1})/2 + h/8 (f_k - f_{k+1})); path: the Simpson defect and
             |theta_m| <= theta_max as an inequality (the compressed Hermite-Simpson form).

x0 and the target are NLP parameters p = [x0, target] (stage 0's and the last stage's path
equalities), so each solver is built once and reused; the initial guess is IPOPT's
(Transcription.initial_guess) mapped into the stage variables, and solutions are mapped
back onto the IPOPT decision vector, where tr.evaluate re-checks their defects and J.
"""

import os
import tempfile
import time

import casadi as ca
import numpy as np

import ipopt_reference as ref

NX, NU = ref.NX, ref.NU
NS = NX + NU + 1  # stage state [x, u, T]

LIFTINGS = ("separated", "explicit", "condensed")

# Which copies carry bounds (see the docstring): "T" bounds T at every stage (else at stage 0
# only), "copies" bounds x_{k+1}, u_{k+1} in the control as well as in the next state.
BEST_BOUNDS = ("T", "copies")

# FATROP's return flags (fatrop::IpSolverReturnFlag; -1: an exception inside the solver).
FATROP_STATUS = {0: "Success", 1: "MaxIterExceeded", 2: "StopAtAcceptablePoint",
                 3: "LocalInfeasibility", 4: "LineSearchFailed", 5: "ErrorInStepComputation",
                 6: "Unknown", -1: "Exception"}

# FATROP's defaults match IPOPT's (tol 1e-8 on the same scaled error with s_max = 100,
# acceptable 1e-6 over 15 iterations, constr_viol_tol 1e-4); max_iter as the IPOPT reference.
BASE_OPTIONS = {"print_level": 0, "max_iter": 3000, "tol": 1e-8}


def control_size(lifting):
    return {"separated": 2 * (NX + NU), "explicit": NX + 2 * NU,
            "condensed": NX + 2 * NU}[lifting]


class FatropTranscription:
    """The stage form of `tr` (an ipopt_reference.Transcription) solved by FATROP."""

    def __init__(self, tr, lifting="separated", bounds=("T", "copies"), fatrop=None, jit=False,
                 jit_flags=("-O3",)):
        if lifting not in LIFTINGS:
            raise ValueError(f"lifting: expected one of {LIFTINGS}, got {lifting!r}")
        self.tr, self.lifting, self.bounds = tr, lifting, tuple(bounds)
        nodes = tr.nodes
        nc = control_size(lifting)
        self.nc = nc
        self.nz = (nodes - 1) * (NS + nc) + NS
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", 2 * NX)
        offsets = [k * (NS + nc) for k in range(nodes)]
        states = [z[o : o + NS] for o in offsets]
        controls = [z[o + NS : o + NS + nc] for o in offsets[:-1]]

        lower, upper = np.full(self.nz, -np.inf), np.full(self.nz, np.inf)

        def bound_point(offset, theta=True, u=True):
            # A point [x, u] at `offset`: theta, F and omega as in the NLP.
            if theta:
                lower[offset + 4], upper[offset + 4] = -ref.THETA_MAX, ref.THETA_MAX
            if u:
                lower[offset + NX], upper[offset + NX] = 0.0, ref.F_MAX
                lower[offset + NX + 1], upper[offset + NX + 1] = -ref.OMEGA_MAX, ref.OMEGA_MAX

        rows, equality = [], []
        # Per interval: its three points (state, control) and h, in stage k's variables only.
        points = []
        w_points = []  # the IPOPT decision vector's points, as expressions of z
        for k in range(nodes - 1):
            s, c, o = states[k], controls[k], offsets[k]
            x_a, u_a, big_t = s[:NX], s[NX : NX + NU], s[NX + NU]
            h = big_t / (nodes - 1)
            f_a = ref.dynamics(x_a, u_a)
            bound_point(o)
            if k == 0 or "T" in bounds:
                lower[o + NS - 1], upper[o + NS - 1] = ref.T_MIN, ref.T_MAX
            if lifting == "separated":
                x_m, u_m = c[:NX], c[NX : NX + NU]
                x_b, u_b = c[NX + NU : 2 * NX + NU], c[2 * NX + NU :]
                f_m, f_b = ref.dynamics(x_m, u_m), ref.dynamics(x_b, u_b)
                gap = ca.vertcat(x_b, u_b, big_t)
                path = ca.vertcat(*ref.hermite_simpson_defects(x_a, x_m, x_b, f_a, f_m, f_b, h))
                path_eq = [True] * (2 * NX)
                bound_point(o + NS)
                if "copies" in bounds:
                    bound_point(o + NS + NX + NU)
            elif lifting == "explicit":
                x_m, u_m, u_b = c[:NX], c[NX : NX + NU], c[NX + NU :]
                f_m = ref.dynamics(x_m, u_m)
                x_b = 5 * x_a - 4 * x_m + h * (f_a + 2 * f_m)
                f_b = ref.dynamics(x_b, u_b)
                gap = ca.vertcat(x_b, u_b, big_t)
                path = ref.hermite_simpson_defects(x_a, x_m, x_b, f_a, f_m, f_b, h)[0]
                path_eq = [True] * NX
                bound_point(o + NS)
                if "copies" in bounds:
                    bound_point(o + NS + NU, theta=False)
            else:  # condensed
                u_m, x_b, u_b = c[:NU], c[NU : NU + NX], c[NU + NX :]
                f_b = ref.dynamics(x_b, u_b)
                x_m = (x_a + x_b) / 2 + h / 8 * (f_a - f_b)
                f_m = ref.dynamics(x_m, u_m)
                path = ca.vertcat(
                    ref.hermite_simpson_defects(x_a, x_m, x_b, f_a, f_m, f_b, h)[1], x_m[4])
                path_eq = [True] * NX + [False]
                gap = ca.vertcat(x_b, u_b, big_t)
                # u_m's bounds (theta_m is the path inequality above).
                lower[o + NS], upper[o + NS] = 0.0, ref.F_MAX
                lower[o + NS + 1], upper[o + NS + 1] = -ref.OMEGA_MAX, ref.OMEGA_MAX
                if "copies" in bounds:
                    bound_point(o + NS + NU)
            rows.append(states[k + 1] - gap)
            equality += [True] * NS
            if k == 0:
                rows.append(x_a - p[:NX])
                equality += [True] * NX
            rows.append(path)
            equality += path_eq
            points.append((u_a, u_m, u_b, h))
            w_points += [x_a, u_a, x_m, u_m]
        last = states[-1]
        bound_point(offsets[-1])
        if "T" in bounds:
            lower[offsets[-1] + NS - 1], upper[offsets[-1] + NS - 1] = ref.T_MIN, ref.T_MAX
        rows.append(last[:NX] - p[NX:])
        equality += [True] * NX
        w_points += [last[:NX], last[NX : NX + NU], states[0][NS - 1]]
        g = ca.vertcat(*rows)
        self.lbg = np.zeros(g.shape[0])
        self.ubg = np.zeros(g.shape[0])
        if lifting == "condensed":
            # Only the theta_m rows are inequalities.
            ineq = ~np.array(equality)
            self.lbg[ineq], self.ubg[ineq] = -ref.THETA_MAX, ref.THETA_MAX

        def simpson(integrand):
            return sum(h / 6 * (integrand(u_a) + 4 * integrand(u_m) + integrand(u_b))
                       for u_a, u_m, u_b, h in points)

        self.costs = ref.objectives(states[0][NS - 1], simpson)
        self.lbz, self.ubz = lower, upper
        self.to_w = ca.Function("to_w", [z], [ca.vertcat(*w_points)])
        self.equality = equality
        options = {
            "structure_detection": "auto",
            "expand": True,
            "equality": equality,
            "fatrop": dict(BASE_OPTIONS, **(fatrop or {})),
            "print_time": False,
            "record_time": True,
        }
        if jit:
            options.update({"jit": True, "compiler": "shell", "jit_cleanup": False,
                            "jit_options": {"flags": list(jit_flags), "compiler": "gcc",
                                            "cleanup": False}})
        self.options = options
        self._nlp = {name: {"x": z, "p": p, "f": f, "g": g} for name, f in self.costs.items()}
        self._solvers = {}
        self.build_s = 0.0
        self.structure = None

    def solver(self, name):
        """The nlpsol of one stage objective, built on first use (jit compiles it then)."""
        if name not in self._solvers:
            # The CasADi interface writes nlp_hess_l.casadi into the working directory (and
            # jit its sources): build in a scratch directory.
            start = time.perf_counter()
            cwd = os.getcwd()
            with tempfile.TemporaryDirectory() as scratch:
                os.chdir(scratch)
                try:
                    self._solvers[name] = ca.nlpsol(f"fatrop_{name}", "fatrop", self._nlp[name],
                                                    self.options)
                finally:
                    os.chdir(cwd)
            self.build_s += time.perf_counter() - start
        return self._solvers[name]

    def pack(self, w):
        """Stage variables from the IPOPT decision vector (its initial guess, say)."""
        tr, nodes = self.tr, self.tr.nodes
        pts = np.asarray(w[:-1], float).reshape(tr.points, ref.NW_POINT)
        big_t = float(w[-1])
        z = []
        for k in range(nodes):
            z += [pts[2 * k, :NX], pts[2 * k, NX:], [big_t]]
            if k == nodes - 1:
                break
            m, b = pts[2 * k + 1], pts[2 * k + 2]
            if self.lifting == "separated":
                z += [m, b]
            elif self.lifting == "explicit":
                z += [m, b[NX:]]
            else:
                z += [m[NX:], b]
        return np.concatenate(z)

    def _run(self, name, z0, p):
        solver = self.solver(name)
        sol = solver(x0=z0, p=p, lbx=self.lbz, ubx=self.ubz, lbg=self.lbg, ubg=self.ubg)
        stats = solver.stats()
        if self.structure is None and "nx" in stats:
            self.structure = {key: stats[key] for key in ("N", "nx", "nu", "ng")}
        return np.array(sol["x"]).ravel(), float(sol["f"]), stats

    def solve(self, objective, x0, target, guess="distance", continuation="paper"):
        """As Transcription.solve: the same guess, stages and continuations; w is the
        solution on the IPOPT decision vector."""
        p = np.concatenate([x0, target])
        z = self.pack(self.tr.initial_guess(x0, target, guess))
        stage1 = "toc1" if continuation == "paper" else "toc1_smoothed"
        stages = ["qoc"] if objective == "qoc" else [stage1, "toc2"]
        total_s, cpu_s, fatrop_s, iterations, stage_status, stage_w = 0.0, 0.0, 0.0, 0, [], []
        for name in stages:
            z, cost, stats = self._run(name, z, p)
            stage_w.append(np.array(self.to_w(z)).ravel())
            total_s += stats["t_wall_total"]
            cpu_s += stats["t_proc_total"]
            fatrop_s += stats["fatrop"]["time_total"]
            iterations += stats["iter_count"]
            # return_status is 0 on success, else 1; the reason is FATROP's return_flag.
            code = int(stats["fatrop"]["return_flag"])
            stage_status.append(FATROP_STATUS.get(code, str(code)))
        w = stage_w[-1]
        return {
            "status": "converged" if stage_status[-1] == "Success" else stage_status[-1],
            "stages": stage_status,
            "J": cost,
            "T": float(w[-1]),
            "iterations": iterations,
            "solve_ms": 1e3 * total_s,
            "cpu_ms": 1e3 * cpu_s,
            "fatrop_ms": 1e3 * fatrop_s,
            "w": w,
            "w_stage1": stage_w[0],
        }

    def defect(self, w, x0, target):
        """Max defect of the IPOPT NLP at w (the FATROP solution mapped back)."""
        g = self.tr.evaluate(w, np.concatenate([x0, target]))[0]
        return float(np.max(np.abs(np.array(g))))


def describe(options):
    return ", ".join(f"{k}={v}" for k, v in sorted(options.items()))


if __name__ == "__main__":
    # Smoke test: the paper's example with each lifting.
    tr = ref.Transcription(30)
    x0, target = np.array(ref.EXAMPLE_X0), np.zeros(NX)
    for lifting in LIFTINGS:
        ft = FatropTranscription(tr, lifting)
        for objective in ("qoc", "toc"):
            r = ft.solve(objective, x0, target)
            print(f"{lifting:<9} {objective}: {r['status']} {r['stages']} J = {r['J']:.5f} "
                  f"T = {r['T']:.5f} it {r['iterations']} {r['solve_ms']:.1f} ms "
                  f"(fatrop {r['fatrop_ms']:.1f}) defect {ft.defect(r['w'], x0, target):.1e} "
                  f"structure {ft.structure['nx'][:2]} {ft.structure['nu'][:2]} "
                  f"{ft.structure['ng'][:3]} N {ft.structure['N']}")

