"""IPOPT's constraint Jacobian and Lagrangian Hessian with the equations of motion
differentiated point by point (:func:`pointwise_derivatives`), from the per-point derivatives
each model's equations compile (``Equations.point_derivatives``)."""

import casadi as ca
import numpy as np

from ..runtime.codegen import vm_map

__all__ = ["COMPILE_FROM_POINTS", "pointwise_derivatives"]

# Compiled, the per-point derivatives run several times faster than on CasADi's VM; the
# compile is paid once per model structure (then cached), and on a first run in the
# background while the solve starts on the VM (flexarm.runtime.codegen): worth it from about
# a hundred collocation points.
#: Collocation points from which the per-point derivatives are compiled rather than run on
#: CasADi's virtual machine.
COMPILE_FROM_POINTS = 100


def pointwise_derivatives(opti, heavy):
    """IPOPT's constraint Jacobian and Lagrangian Hessian with the equations of motion
    differentiated point by point.

    CasADi's own derivatives of the mapped residual run forward-over-reverse sweeps on its
    virtual machine; the symbolic per-point Hessian (CSE, structural zeros) is several times
    cheaper there, and cheaper again compiled. The
    points' arguments are linear in the NLP variables, z = E x (E constant), so the
    residuals contribute E^T blockdiag(H_k) E to the Hessian and blockdiag(J_k) E to the
    Jacobian; CasADi differentiates everything else (collocation equations, bounds,
    objective) as usual.
    """
    x, g, lam_g = opti.x, opti.g, opti.lam_g
    ng = g.shape[0]
    lam_f = ca.MX.sym("lam_f")
    index_of = ca.Function("index_of", [lam_g], [ca.vertcat(*[ca.vec(opti.dual(b.constraint))
                                                              for b in heavy])])
    res_rows = np.array(index_of(np.arange(ng, dtype=float))).ravel().astype(int)
    other = np.setdiff1d(np.arange(ng), res_rows)
    # the other rows, with the residuals cut out of the graph so that differentiating them
    # does not sweep through the residuals again
    g_other = ca.graph_substitute(g, [b.raw for b in heavy],
                                  [ca.MX.zeros(b.raw.sparsity()) for b in heavy])[other.tolist()]
    J_other = ca.jacobian(g_other, x)
    H_other = ca.hessian(lam_f * opti.f + ca.dot(lam_g[other.tolist()], g_other), x)[0]
    jac_rows = [_select(other, ng).T @ J_other]
    hess = [H_other]
    start = 0
    compiled = sum(b.Z.shape[1] for b in heavy) >= COMPILE_FROM_POINTS
    for b in heavy:
        jac_pt, hess_pt = b.model.equations.point_derivatives(compiled)
        nz, K = b.Z.shape
        n = b.model.nq
        E = ca.evalf(ca.jacobian(ca.vec(b.Z), x))  # constant: z is linear in x
        p = ca.repmat(ca.DM(b.model.dynamics.parameter_values), 1, K)
        rows = res_rows[start:start + n * K]
        start += n * K
        scale = np.tile(b.scale, K)
        mu = ca.reshape(scale * lam_g[rows.tolist()], n, K)
        # on the VM (no compiler, or too few points to compile) over every core
        Js = vm_map(jac_pt, K)(b.Z, p)
        Hs = vm_map(hess_pt, K)(b.Z, mu, p)
        Jb = ca.diagcat(*ca.horzsplit(Js, nz))
        Hb = ca.diagcat(*ca.horzsplit(Hs, nz))
        jac_rows.append(_select(rows, ng).T @ (ca.diag(ca.DM(scale)) @ (Jb @ E)))
        hess.append(E.T @ Hb @ E)
    J = sum(jac_rows[1:], jac_rows[0])
    H = ca.triu(sum(hess[1:], hess[0]))
    p = opti.p
    return {"jac_g": ca.Function("jac_g", [x, p], [g, J], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("hess_lag", [x, p, lam_f, lam_g], [H],
                                    ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])}


def _select(rows, n):
    """The constant 0/1 matrix picking ``rows`` out of n."""
    return ca.DM(ca.Sparsity.triplet(len(rows), n, list(range(len(rows))),
                                     [int(r) for r in rows]), 1.0)
