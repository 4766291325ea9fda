"""The point-to-point task: a model, an LQI from a controller file, one closed-loop run."""

import numpy as np

from .errors import ControllerError
from .lqi import load_controller, lqi
from .model import load_model
from .simulate import simulate

__all__ = ["run_ptp", "build_ptp", "design_lqi", "simulate_task"]


def design_lqi(model, spec):
    """The LQI of a controller specification (its target and weights) designed on ``model``."""
    return lqi(model, spec["target"], spec["Q"], spec["R"], rigid=spec["rigid"])


def build_ptp(model="spherical_rrp", controller="lqi_paper", overrides=None):
    """Load the model and design the controller of a PTP task; returns (model, ctrl, spec)."""
    arm = load_model(model, overrides)
    spec = load_controller(controller)
    nj = arm.ntau
    for key in ("start", "target"):
        if len(spec[key]) != nj:
            raise ControllerError(f"{spec['path']}: key '{key}' must give {nj} joint values.")
        q = np.zeros(arm.nq)
        q[:nj] = spec[key]
        arm.check_q(q, f"the {key} of {spec['path']}")
    ctrl = design_lqi(arm, spec)
    return arm, ctrl, spec


def simulate_task(model, spec, tf=None, dt=None, integrator="cvodes", rtol=1e-6, atol=1e-8):
    """Design a controller file's controller on ``model`` and simulate its task; returns
    (controller, SimulationResult)."""
    ctrl = design_lqi(model, spec)
    res = simulate(model, ctrl, spec["start"], tf or spec["tf"], dt or spec["dt"],
                   integrator=integrator, rtol=rtol, atol=atol)
    res.metadata["controller_file"] = spec["path"]
    return ctrl, res


def run_ptp(model="spherical_rrp", controller="lqi_paper", overrides=None, tf=None,
            integrator="cvodes", rtol=1e-6, atol=1e-8, dt=None):
    """Simulate a controller file's PTP task on a model; returns (model, ctrl, result)."""
    arm, _, spec = build_ptp(model, controller, overrides)
    ctrl, res = simulate_task(arm, spec, tf, dt, integrator, rtol, atol)
    return arm, ctrl, res
