"""Euler-Lagrange equations by CasADi automatic differentiation (no hand-derived dynamics).

    M(q) qdd + h(q, qd) + dV/dq = B tau - D qd_joints - beta K_f(q) qd_f

with M = d2T/dqd2, h = (d/dq dT/dqd) qd - dT/dq, the joint viscous damping D, and the
stiffness-proportional structural damping of the modal coordinates, K_f = d2(strain)/dq_f2 at
the current configuration (it depends on the protruding length r).
"""

import casadi as ca
import numpy as np

from .codegen import compile_function, last_library
from .energies import build_energies

__all__ = ["Derived", "Dynamics", "derive"]


class Derived:
    """The equations of motion with the physical parameters p symbolic: one per model
    structure, shared by every parameter value (sweeps build nothing again).

    Attributes
    ----------
    parametric : dict of casadi.Function
        ``mass_matrix`` (q, p), ``bias`` (q, qd, tau, p), ``explicit`` (q, qd, tau, p),
        ``ode`` (x, tau, p), ``implicit`` (q, qd, qdd, tau, p), ``energy`` (q, qd, p),
        ``stiffness`` (q, p), ``potential_gradient`` (q, p).
    symbols : dict
        The SX symbols (q, qd, qdd, tau, p) and expressions (T, V, M, rhs, qdd_expr).
    cache : dict
        Per-structure products (compiled code, reduced models) that later modules memoise.
    """

    def __init__(self, nq, ntau, parametric, specs, symbols, flexible_index, parameter_names):
        self.nq, self.ntau = nq, ntau
        self.parametric = parametric
        self.specs = specs
        self.symbols = symbols
        self.flexible_index = flexible_index
        self.parameter_names = parameter_names
        self.cache = {}
        self.name = "model"  # the chain's name: names the compiled libraries
        self._compiled = {}

    def compiled(self, kind="ode"):
        """See :meth:`Dynamics.compiled` (one compiled library per structure)."""
        if kind not in ("ode", "implicit"):
            raise ValueError(f"kind must be 'ode' or 'implicit', not {kind!r}.")
        if kind not in self._compiled:
            s = self.symbols
            tag = self.name
            if kind == "ode":
                x = ca.SX.sym("x", 2 * self.nq)
                f = self.parametric["ode"]
                fun = ca.Function(f"{tag}_ode", [x, s["tau"], s["p"]], [f(x, s["tau"], s["p"])],
                                  ["x", "tau", "p"], ["xdot"], {"cse": True})
            else:
                f = self.parametric["implicit"]
                args = [s["q"], s["qd"], s["qdd"], s["tau"], s["p"]]
                fun = ca.Function(f"{tag}_implicit", args, [f(*args)],
                                  ["q", "qd", "qdd", "tau", "p"], ["residual"], {"cse": True})
            stats = {}
            out = compile_function(fun, with_jacobian=False, stats=stats)
            if out is not fun:
                out = ca.external(out.name(), last_library(out.name()),
                                  {"enable_fd": True, "fd_method": "forward"})
            self._compiled[kind] = (out, stats)
        return self._compiled[kind]


class Dynamics:
    """The model's equations of motion with its parameter values bound.

    The attributes ``mass_matrix``, ``bias``, ``explicit``, ``ode``, ``implicit``, ``energy``,
    ``stiffness`` and ``potential_gradient`` are CasADi Functions without the input p (built
    on first use); ``parametric`` holds them with p as the last input, its names in
    ``parameter_names``.
    """

    def __init__(self, derived, values):
        self.derived = derived
        self.parameter_values = np.asarray(values, dtype=float)
        self._bound = {}

    def __getattr__(self, name):
        derived = self.__dict__.get("derived")
        if derived is None or name.startswith("__"):
            raise AttributeError(name)
        if name in derived.parametric:
            bound = self.__dict__["_bound"]
            if name not in bound:
                ins, outs, names_in, names_out = derived.specs[name]
                p = derived.symbols["p"]
                values = ca.DM(self.parameter_values)
                bound[name] = ca.Function(name, ins, [ca.substitute(o, p, values) for o in outs],
                                          names_in, names_out)
            return bound[name]
        if name in ("parametric", "symbols", "flexible_index", "parameter_names", "nq", "ntau",
                    "cache"):
            return getattr(derived, name)
        raise AttributeError(name)

    def compiled(self, kind="ode"):
        """The parametric ODE ``(x, tau, p) -> xdot`` (``kind="ode"``) or implicit residual
        ``(q, qd, qdd, tau, p) -> M qdd - rhs`` (``"implicit"``), compiled to C once per model
        structure where a compiler exists (else CasADi's VM), with derivatives by forward
        differences of the compiled code, as SUNDIALS does by default (exact AD Jacobians stay
        on the uncompiled Functions). Returns (Function, stats of the compilation)."""
        return self.derived.compiled(kind)


def derive(chain):
    """Derive the equations of motion of a chain (parameters symbolic)."""
    nq, nj = chain.nq, chain.njoints
    q = ca.SX.sym("q", nq)
    qd = ca.SX.sym("qd", nq)
    qdd = ca.SX.sym("qdd", nq)
    tau = ca.SX.sym("tau", nj)
    p = chain.params.vector
    en = build_energies(chain, q, qd)
    T, V = en.kinetic, en.potential
    dT_dqd = ca.gradient(T, qd)
    M = ca.jacobian(dT_dqd, qd)
    M = 0.5 * (M + M.T)
    h = ca.jtimes(dT_dqd, q, qd) - ca.gradient(T, q)
    dV = ca.gradient(V, q)
    Q = ca.SX.zeros(nq)
    for j, joint in enumerate(chain.joints):
        Q[j] = tau[j] - joint.damping * qd[j]
    fi = en.flexible_index
    if fi:
        qf = ca.vertcat(*[q[i] for i in fi])
        Kf = ca.hessian(en.strain, qf)[0]
        beta = ca.vertcat(*en.damping_ratio)
        qdf = ca.vertcat(*[qd[i] for i in fi])
        damp = -(beta * (Kf @ qdf))
        for k, i in enumerate(fi):
            Q[i] = Q[i] + damp[k]
    rhs = Q - h - dV
    acc = ca.solve(M, rhs)
    x = ca.vertcat(q, qd)
    specs = {
        "mass_matrix": ([q], [M], ["q"], ["M"]),
        "bias": ([q, qd, tau], [rhs], ["q", "qd", "tau"], ["rhs"]),
        "explicit": ([q, qd, tau], [acc], ["q", "qd", "tau"], ["qdd"]),
        "ode": ([x, tau], [ca.vertcat(qd, acc)], ["x", "tau"], ["xdot"]),
        "implicit": ([q, qd, qdd, tau], [M @ qdd - rhs], ["q", "qd", "qdd", "tau"], ["residual"]),
        "energy": ([q, qd], [T, V, en.strain, en.potential - en.strain], ["q", "qd"],
                   ["T", "V", "strain", "gravity"]),
        "stiffness": ([q], [ca.hessian(V, q)[0]], ["q"], ["K"]),
        "potential_gradient": ([q], [dV], ["q"], ["dV"]),
    }
    parametric = {name: ca.Function(name, ins + [p], outs, names_in + ["p"], names_out)
                  for name, (ins, outs, names_in, names_out) in specs.items()}
    symbols = dict(q=q, qd=qd, tau=tau, qdd=qdd, p=p, T=T, V=V, M=M, rhs=rhs, qdd_expr=acc)
    derived = Derived(nq, nj, parametric, specs, symbols, list(fi), list(chain.params.names))
    derived.name = chain.name
    return derived
