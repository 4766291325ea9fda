"""Trajectory optimisation (first part of its issue): small problems, checked by replay."""

import numpy as np
import pytest

from flexarm import load_model
from flexarm.optimize import (Collocation, Limits, MultipleShooting, Objective, OptimizationError,
                              optimize_ptp)
from flexarm.verify import replay

START, TARGET = [0.0, 0.0, 0.2], [np.pi / 4, np.pi / 6, 0.4]


@pytest.fixture(scope="module")
def small():
    """One bending mode per plane and one torsion mode, 8 intervals over 1 s."""
    model = load_model("spherical_rrp", {"link3.modes.bending": 1, "link3.modes.torsion": 1})
    limits = Limits(tau=(60.0, 60.0, 80.0), rate=(2.0, 2.0, 1.0))
    traj = optimize_ptp(model, START, TARGET, T=1.0, N=8, limits=limits,
                        objective=Objective(effort=1.0, vibration=0.0))
    return model, traj, limits, replay(model, traj)


def test_a_small_problem_converges(small):
    model, traj, limits, _ = small
    assert traj.status == "ok", traj.message
    assert traj.iterations < 100 and traj.tau.shape == (8, 3)
    assert np.all(np.abs(traj.tau) <= np.array(limits.tau) + 1e-6)


def test_rest_to_rest_ends_in_the_static_equilibrium(small):
    """The NLP's final state is the model's static equilibrium under gravity at the target
    (the sagged shape, not zero deformation), at rest; the holding input keeps it there."""
    model, traj, _, _ = small
    q_eq = model.static_equilibrium(np.concatenate([TARGET, np.zeros(model.nq - 3)]))
    np.testing.assert_allclose(traj.q[-1], q_eq, atol=1e-9)
    assert np.max(np.abs(q_eq[3:])) > 1e-4  # really sagged
    np.testing.assert_allclose(traj.qd[-1], 0.0, atol=1e-9)
    acc = model.accelerations(q_eq, np.zeros(model.nq), traj.tau_hold)
    assert np.max(np.abs(acc)) < 1e-8


def test_the_replay_agrees_with_the_nlp_and_respects_the_limits(small):
    """CVODES at rtol = atol = 1e-10 with the optimised piecewise-constant input. At the
    interval ends the joints agree with the NLP within 1e-3 rad or m (measured 3e-4); the rates
    stay within their bounds (+1 %) and r inside the stroke margin. The modes agree only
    roughly on this coarse grid (measured 1.2e-3 m against a 1.8e-3 m peak: the input steps
    excite ringing that 1/8-s collocation polynomials cannot follow); the next test shows that
    error falling as the grid is refined."""
    model, traj, limits, rep = small
    assert rep["grid_error"]["joints"] < 1e-3
    rates = np.max(np.abs(rep["qd"][:, :3]), axis=0)
    assert np.all(rates <= 1.01 * np.array(limits.rate))
    assert rep["q"][:, 2].min() >= limits.stroke_margin - 1e-3
    assert rep["q"][:, 2].max() <= 0.77 - limits.stroke_margin + 1e-3


def test_the_replay_disagreement_falls_as_the_grid_is_refined(small):
    """Doubling N from 8 to 16 at least halves the replay-vs-NLP error of joints and modes
    (measured 3.1e-4 -> 8.8e-5 and 1.2e-3 -> 3.8e-4)."""
    model, traj, limits, rep = small
    fine = optimize_ptp(model, START, TARGET, T=1.0, N=16, limits=limits,
                        objective=Objective(effort=1.0, vibration=0.0))
    assert fine.status == "ok", fine.message
    rep_fine = replay(model, fine)
    for key in ("joints", "u", "v", "phi"):
        assert rep_fine["grid_error"][key] < 0.5 * rep["grid_error"][key], key


def test_collocation_and_multiple_shooting_agree_on_a_rigid_problem():
    """Without modes both transcriptions discretise the same smooth problem: equal inputs to
    1e-4 of their size (measured 1e-7)."""
    model = load_model("spherical_rrp", {"link3.modes.bending": 0, "link3.modes.torsion": 0})
    runs = [optimize_ptp(model, START, TARGET, T=1.0, N=8, transcription=tr,
                         objective=Objective(effort=1.0, vibration=0.0))
            for tr in (Collocation(), MultipleShooting())]
    assert all(r.status == "ok" for r in runs), [r.message for r in runs]
    scale = np.abs(runs[0].tau).max()
    np.testing.assert_allclose(runs[0].tau, runs[1].tau, atol=1e-4 * scale)


def test_infeasible_limits_and_bad_targets_are_reported():
    model = load_model("spherical_rrp", {"link3.modes.bending": 0, "link3.modes.torsion": 0})
    with pytest.raises(OptimizationError, match="outside the stroke"):
        optimize_ptp(model, START, [0, 0, 0.76], T=1.0, N=4)
    tight = optimize_ptp(model, START, TARGET, T=0.3, N=6, limits=Limits(tau=(1.0, 1.0, 1.0)),
                         objective=Objective(effort=1.0, vibration=0.0),
                         ipopt_options={"ipopt.max_iter": 100})
    assert tight.status == "not_converged"
    assert "limits" in tight.message or "iteration" in tight.message
