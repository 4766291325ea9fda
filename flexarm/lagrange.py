"""Euler-Lagrange equations by CasADi automatic differentiation (no hand-derived dynamics).

    M(q) qdd + h(q, qd) + dV/dq = B tau - D qd_joints - beta K_f(q) qd_f

with M = d2T/dqd2, h = (d/dq dT/dqd) qd - dT/dq, the joint viscous damping D, and the
stiffness-proportional structural damping of the modal coordinates, K_f = d2(strain)/dq_f2 at
the current configuration (it depends on the protruding length r).
"""

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .energies import build_energies

__all__ = ["Dynamics", "derive"]


@dataclass
class Dynamics:
    """CasADi Functions of the equations of motion, with named inputs and outputs.

    The attributes ``mass_matrix`` ... ``stiffness`` have the model's parameter values bound;
    ``parametric`` holds the same Functions with the parameter vector ``p`` as last input
    (its names in ``parameter_names``), for code that changes parameters without rebuilding.
    """

    nq: int
    ntau: int
    mass_matrix: ca.Function  # q -> M
    bias: ca.Function  # (q, qd, tau) -> rhs = Q - h - dV/dq
    explicit: ca.Function  # (q, qd, tau) -> qdd
    ode: ca.Function  # (x, tau) -> xdot, x = [q; qd]
    implicit: ca.Function  # (q, qd, qdd, tau) -> M qdd - rhs
    energy: ca.Function  # (q, qd) -> (T, V, strain, gravity)
    stiffness: ca.Function  # q -> d2V/dq2 (gravity and strain)
    potential_gradient: ca.Function  # q -> dV/dq
    flexible_index: list
    parametric: dict  # name -> Function with the extra input p
    parameter_names: list
    parameter_values: np.ndarray
    symbols: dict  # the SX symbols and expressions, for those who build on them


def derive(chain):
    """Derive the equations of motion of a chain."""
    nq, nj = chain.nq, chain.njoints
    q = ca.SX.sym("q", nq)
    qd = ca.SX.sym("qd", nq)
    qdd = ca.SX.sym("qdd", nq)
    tau = ca.SX.sym("tau", nj)
    p = chain.params.vector
    values = chain.params.value_vector()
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
    parametric, bound = {}, {}
    for name, (ins, outs, names_in, names_out) in specs.items():
        parametric[name] = ca.Function(name, ins + [p], outs, names_in + ["p"], names_out)
        fixed = [ca.substitute(o, p, ca.DM(values)) for o in outs]
        bound[name] = ca.Function(name, ins, fixed, names_in, names_out)
    return Dynamics(
        nq=nq,
        ntau=nj,
        flexible_index=list(fi),
        parametric=parametric,
        parameter_names=list(chain.params.names),
        parameter_values=values,
        symbols=dict(q=q, qd=qd, tau=tau, qdd=qdd, p=p, T=T, V=V, M=M, rhs=rhs, qdd_expr=acc),
        **bound,
    )
