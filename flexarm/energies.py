"""Kinetic and potential energies of a chain, as CasADi SX expressions of (q, qd).

Kinetic energy uses the velocity of *material* points (design §5): a link on a prismatic
joint slides through its guide, so a material point of it passes the stations at the rate
r_dot. With the station s = xi * length (xi fixed), the material velocity is

    v = dp/dt|_xi + (s_dot_material - s_dot_station) * dp/ds,

and likewise for the rate of the section's rotation matrix (eq. 19 applied to a point that
moves along the link). Sections carry their rotary and torsional inertia: integrating eq. (8)
over the cross-section gives 1/2 rho tr(Rdot S Rdot^T) per unit length, S = int s s^T dA.
"""

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .beams import gauss_legendre, gram_matrix

__all__ = ["Energies", "build_energies"]


@dataclass
class Energies:
    """The chain's energies and the pieces the equations of motion need."""

    kinetic: ca.SX  # T(q, qd)
    potential: ca.SX  # V(q): gravity + strain
    strain: ca.SX  # strain energy alone
    gravity: ca.SX  # gravity potential alone
    flexible_index: list  # indices of the modal coordinates in q
    damping_ratio: list  # structural beta (s) of each modal coordinate


def _vee_skew(W):
    """Angular velocity (body axes) from W = R^T Rdot: the axial vector of its skew part."""
    return ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]) / 2


def _rate(expr, q, qd):
    return ca.jtimes(expr, q, qd)


def _rigid_body_kinetic(T, q, qd, mass, com, inertia_diag, about_com):
    """Kinetic energy of a rigid body fixed to the frame T.

    ``inertia_diag`` is taken about the mass centre (``about_com``) or about the frame origin.
    """
    R, p = T[:3, :3], T[:3, 3]
    Rd, pd = _rate(R, q, qd), _rate(p, q, qd)
    c = ca.DM(com)
    omega = _vee_skew(R.T @ Rd)
    I = ca.diag(ca.DM(inertia_diag))
    if about_com:
        vc = pd + Rd @ c
        return 0.5 * mass * ca.dot(vc, vc) + 0.5 * ca.mtimes([omega.T, I, omega])
    return (0.5 * mass * ca.dot(pd, pd) + mass * ca.dot(pd, Rd @ c)
            + 0.5 * ca.mtimes([omega.T, I, omega]))


def _height(T, com):
    return (T @ ca.vertcat(*com, 1))[2]


def _segment_energies(chain, q, qd, base, link, seg):
    """Kinetic and gravity energies of one segment by Gauss-Legendre quadrature along it."""
    rho, A = link.density, link.area
    Ix = link.second_moment
    # section second moments in link axes: beam axes y, z carry I each, the axis none
    S_beam = np.diag([0.0, Ix, Ix])
    Ax = link.axis_matrix
    S = ca.DM(Ax @ S_beam @ Ax.T)
    length = chain.segment_length(q, link, seg)
    length_rate = _rate(length, q, qd)
    n_nodes = link.quadrature if seg.flexible else 2  # a rigid segment's integrand is quadratic
    xi_nodes, weights = gauss_legendre(n_nodes)
    delta = ca.SX.sym("delta")
    kinetic, gravity = 0, 0
    if seg.part == "outside":
        s_material = q[link.index] * 0 + qd[link.index]
    elif seg.part == "inside":
        s_material = -qd[link.index]
    else:
        s_material = 0
    for xi, w in zip(xi_nodes, weights):
        T_d = chain.segment_frame(q, base, link, seg, float(xi), delta)
        T = ca.substitute(T_d, delta, 0)
        dT = ca.substitute(ca.jacobian(ca.vec(T_d), delta), delta, 0)
        dT = ca.reshape(dT, 4, 4)
        slip = s_material - xi * length_rate
        p, R = T[:3, 3], T[:3, :3]
        v = _rate(p, q, qd) + slip * dT[:3, 3]
        Rd = _rate(R, q, qd) + slip * dT[:3, :3]
        dm = w * length  # quadrature weight in metres
        kinetic += 0.5 * dm * (rho * A * ca.dot(v, v) + rho * ca.trace(Rd @ S @ Rd.T))
        gravity += dm * rho * A * chain.gravity * p[2]
    return kinetic, gravity


def _segment_strain(q, link, seg, length):
    """Strain energy of a flexible segment from dimensionless modal matrices (no re-integration).

    Bending 1/2 EI int v''^2 (EI/L^3), torsion 1/2 GJ int phi'^2 (GJ/L; the paper's eq. 26
    misprints GJ phi^2), axial 1/2 EA int u'^2 (EA/L), Timoshenko bending 1/2 EI int psi'^2 and
    shear 1/2 kappa G A int (v' - psi)^2.
    """
    E, G = link.E, link.G
    EI, GJ, EA = E * link.second_moment, G * link.polar_moment, E * link.area
    kGA = link.shear_factor * G * link.area
    fields = seg.slices()
    energy = 0
    for (kind, plane), (shapes, sl) in fields.items():
        x = q[sl]
        if kind == "bend" and not seg.timoshenko:
            K = gram_matrix(shapes, shapes, 32, 2, 2)
            energy += 0.5 * EI / length**3 * ca.mtimes([x.T, ca.DM(K), x])
        elif kind == "rot":
            K = gram_matrix(shapes, shapes, 32, 1, 1)
            energy += 0.5 * EI / length * ca.mtimes([x.T, ca.DM(K), x])
            bend_shapes, bsl = fields[("bend", plane)]
            y = q[bsl]
            Kvv = gram_matrix(bend_shapes, bend_shapes, 32, 1, 1)  # int Phi' Phi' dxi
            Kvp = gram_matrix(bend_shapes, shapes, 32, 1, 0)  # int Phi' Theta dxi
            Kpp = gram_matrix(shapes, shapes, 32, 0, 0)
            energy += 0.5 * kGA * (
                ca.mtimes([y.T, ca.DM(Kvv), y]) / length
                - 2 * ca.mtimes([y.T, ca.DM(Kvp), x])
                + length * ca.mtimes([x.T, ca.DM(Kpp), x])
            )
        elif kind == "torsion":
            K = gram_matrix(shapes, shapes, 32, 1, 1)
            energy += 0.5 * GJ / length * ca.mtimes([x.T, ca.DM(K), x])
        elif kind == "axial":
            K = gram_matrix(shapes, shapes, 32, 1, 1)
            energy += 0.5 * EA / length * ca.mtimes([x.T, ca.DM(K), x])
    return energy


def build_energies(chain, q, qd):
    """Kinetic, strain and gravity energies of every part of the chain (eqs. 22-26)."""
    g = chain.gravity
    kinetic, gravity, strain = 0, 0, 0
    flexible_index, beta = [], []
    frames = chain.link_frames(q)
    for (base, distal), link in zip(frames, chain.links):
        if not link.flexible:
            body_frame = distal if link.prismatic else base
            if link.mass > 0 or any(link.inertia):
                kinetic += _rigid_body_kinetic(body_frame, q, qd, link.mass, link.com,
                                               link.inertia, about_com=False)
                gravity += link.mass * g * _height(body_frame, link.com)
            continue
        for seg in link.segments:
            k, gr = _segment_energies(chain, q, qd, base, link, seg)
            kinetic += k
            gravity += gr
            if seg.flexible and seg.n:
                strain += _segment_strain(q, link, seg, chain.segment_length(q, link, seg))
                flexible_index += list(range(seg.offset, seg.offset + seg.n))
                beta += [link.structural_damping] * seg.n
    for body in chain.bodies:
        link = chain.links[body.link]
        base, distal = frames[body.link]
        T = distal if body.at == "tip" else chain.inner_frame(q, base, link)
        if body.inertia is None:
            kinetic += _rigid_body_kinetic(T, q, qd, body.mass, body.offset, (0, 0, 0), True)
        else:
            kinetic += _rigid_body_kinetic(T, q, qd, body.mass, body.offset, body.inertia, True)
        gravity += body.mass * g * _height(T, body.offset)
    for j, joint in enumerate(chain.joints):
        kinetic += 0.5 * joint.drive_inertia * qd[j] ** 2
    return Energies(kinetic, gravity + strain, strain, gravity, flexible_index, beta)
