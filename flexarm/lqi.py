"""LQI: linear-quadratic regulator with integral action, designed on a linearisation.

State of the design (the paper's eq. 32 for the spherical arm):
x = [q_j, qd_j, integral(q_j - q_jd)] with the rigid sub-model, or the full state plus the
integrals without ``rigid``. The law is u = -K [x - x_d; integral e]; python-control solves the
Riccati equation.
"""

import math
from dataclasses import dataclass, field
from pathlib import Path

import control
import numpy as np

from .errors import ControllerError
from .linearize import linearize
from .resources import bundled_file
from .spec import read_toml

__all__ = ["LQIController", "lqi", "load_controller"]


@dataclass
class LQIController:
    """An LQI law u = -K [x[state_index] - x_d[state_index]; z], z' = q_j - q_jd.

    Attributes
    ----------
    K : ndarray (n_u, n_x + n_j)
    poles : ndarray
        Closed-loop eigenvalues of the design model.
    target : ndarray
        The full target configuration x_d = [q_d; 0].
    state_index : ndarray
        Indices into the model state [q; qd] that are fed back.
    rigid : bool
    Q, R : ndarray
        The weights.
    """

    K: np.ndarray
    poles: np.ndarray
    target_q: np.ndarray
    state_index: np.ndarray
    nj: int
    rigid: bool
    Q: np.ndarray
    R: np.ndarray
    state_names: list = field(default_factory=list)
    design_system: object = None

    def control(self, x, z):
        """The input for the model state x = [q; qd] and the integral states z."""
        xd = np.concatenate([self.target_q, np.zeros_like(self.target_q)])
        err = np.asarray(x)[self.state_index] - xd[self.state_index]
        return -self.K @ np.concatenate([err, z])

    def to_dict(self):
        """Plain description (JSON-safe) recorded with every result."""
        return {
            "kind": "lqi", "rigid": self.rigid, "K": self.K.tolist(),
            "poles_real": self.poles.real.tolist(), "poles_imag": self.poles.imag.tolist(),
            "target_q": self.target_q.tolist(), "state_names": self.state_names,
            "Q_diag": np.diag(self.Q).tolist(), "R_diag": np.diag(self.R).tolist(),
        }


def _weight(name, W, n, definite):
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (n, n):
        raise ControllerError(f"{name} must be {n}x{n} (or {n} diagonal values), got shape {W.shape}.")
    if not np.all(np.isfinite(W)):
        raise ControllerError(f"{name} has a non-finite entry.")
    if not np.allclose(W, W.T, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise ControllerError(f"{name} must be symmetric.")
    eig = np.linalg.eigvalsh(W)
    tol = -1e-12 * max(1.0, np.abs(W).max())
    if definite and eig.min() <= 0:
        raise ControllerError(f"{name} must be positive definite.")
    if not definite and eig.min() < tol:
        raise ControllerError(f"{name} must be positive semidefinite.")
    return W


def lqi(model, target, Q, R, rigid=True):
    """Design an LQI on the linearisation of ``model`` at ``target``.

    Parameters
    ----------
    model : flexarm.Model
    target : array_like
        Target joint values (n_j) or a full configuration (nq; modal values are then the
        linearisation point of the flexible design).
    Q : array_like
        State weight on [x, integrals], (n_x + n_j) square or its diagonal.
    R : array_like
        Input weight, n_j square or its diagonal.
    rigid : bool
        Design on the rigid sub-model (the paper's choice) or on the full flexible one.

    Returns
    -------
    LQIController
    """
    nj = model.ntau
    target = np.asarray(target, dtype=float).ravel()
    if target.size == nj:
        q_t = np.zeros(model.nq)
        q_t[:nj] = target
    elif target.size == model.nq:
        q_t = target.copy()
    else:
        raise ControllerError(f"the target must have {nj} joint values or {model.nq} coordinates, "
                              f"got {target.size}.")
    q_t = model.check_q(q_t, "the target")
    sys = linearize(model, q_t, rigid=rigid)
    nx = sys.nstates
    Qw = _weight("Q", Q, nx + nj, definite=False)
    Rw = _weight("R", R, nj, definite=True)
    C = np.zeros((nj, nx))
    C[:, :nj] = np.eye(nj)  # the integrated errors are those of the joint coordinates
    K, _, poles = control.lqr(sys, Qw, Rw, integral_action=C)
    if rigid:
        index = np.concatenate([np.arange(nj), model.nq + np.arange(nj)])
    else:
        index = np.arange(2 * model.nq)
    names = list(sys.state_labels) + [f"int_{c}" for c in model.coordinates[:nj]]
    return LQIController(np.asarray(K), np.asarray(poles), q_t, index, nj, rigid, Qw, Rw, names,
                         sys)


def load_controller(spec):
    """Read a controller/manoeuvre TOML (path or bundled name, e.g. ``"lqi_paper"``).

    Returns a dict with ``Q``, ``R``, ``rigid``, ``start``, ``target`` (joint values, SI) and
    ``tf``, ``dt``.
    """
    path = Path(spec)
    if not (path.suffix == ".toml" or path.exists()):
        path = bundled_file("controllers", str(spec)) or path
    if not path.exists():
        raise ControllerError(f"controller file {spec} does not exist.")
    raw = read_toml(path, ControllerError)
    known = {"name", "description", "model", "kind", "rigid", "Q_diag", "R_diag", "start", "target",
             "tf", "dt"}
    for key in raw:
        if key not in known:
            raise ControllerError(f"{path}: unknown key '{key}' (known keys: {', '.join(sorted(known))}).")
    for key in ("Q_diag", "R_diag", "start", "target"):
        if key not in raw:
            raise ControllerError(f"{path}: missing key '{key}'.")
    if raw.get("kind", "lqi") != "lqi":
        raise ControllerError(f"{path}: key 'kind' must be 'lqi'.")

    def joints(key):
        table = raw[key]
        if not isinstance(table, dict) or "q" not in table:
            raise ControllerError(f"{path}: key '{key}' must be a table with 'q' (and "
                                  "optionally 'deg', the indices given in degrees).")
        values = [float(v) for v in table["q"]]
        for k in table.get("deg", []):
            values[k] = math.radians(values[k])
        return values

    out = {"path": str(path), "name": raw.get("name", path.stem), "rigid": bool(raw.get("rigid", True)),
           "Q": [float(v) for v in raw["Q_diag"]], "R": [float(v) for v in raw["R_diag"]],
           "start": joints("start"), "target": joints("target"),
           "tf": float(raw.get("tf", 5.0)), "dt": float(raw.get("dt", 0.002))}
    for key in ("tf", "dt"):
        if not (math.isfinite(out[key]) and out[key] > 0):
            raise ControllerError(f"{path}: key '{key}' must be a positive number.")
    return out

