"""Offline iterative learning control (ILC) laws: the robot program's reference is run,
its path error measured and the reference corrected, iteration after iteration.

Pure functions on sampled signals; the plant is whatever the caller simulates or measures.
Four laws, after the papers in the project's digest:

- arm-side ILC (milling, tracker measurement): ``u+ = Q(u + L~ (I - G_K G_M) e)`` with
  ``L~`` a stable approximate inverse of the controlled robot ``G_R``
  (:func:`arm_side_update`, :func:`stable_inverse`);
- force-measurement ILC (no tracker): the same update on ``e = r - y_r - G_K f``, the
  resolver-side output plus compliance times measured force
  (:func:`force_measurement_error`); it cannot see a constant (kinematic) offset;
- norm-optimal ILC on a linear time-varying model along the path:
  ``u+ = Q(u + L e)``, ``L = (G'VG + W)^-1 G'V``, computed in O(N) by a Riccati recursion
  (state-space models) or a banded solve (time-varying ARX models), never with lifted
  N x N matrices (:func:`norm_optimal`); its monotone-convergence quantity
  ``sigma_max(Q(I - L G))`` (:func:`convergence_factor`);
- ELS-regularised ILC on an impulse-response model (:func:`els_update`).

:func:`run_ilc` iterates any of them, records the error per iteration and stops with a
reason when the error grows.

Conventions. Discrete SISO transfer functions are ``(b, a)`` in powers of z^-1 as in
``scipy.signal.lfilter(b, a, u)``, ``a[0] == 1``, delay = leading zeros of ``b``.
State-space models x[t+1] = A x[t] + B u[t], y = C x + D u, time-varying ones stacked
along a leading time axis: A (N, n, n), B (N, n, m), C (N, p, n), D (N, p, m), x[0] = 0.
Signals are (N,) or (N, m) (one column per axis) sampled at ``dt`` s; errors in mm or rad.
A lifted vector is the (N, m) signal flattened time-major (row-major).

The modules, whose public names are all re-exported here: :mod:`.filters` (Q, stable
inverses, transfer functions on signals), :mod:`.laws` (arm-side, force-measurement and ELS
updates), :mod:`.ltv` (time-varying models along the path), :mod:`.optimal` (norm-optimal
ILC and its convergence check) and :mod:`.iterate` (:func:`run_ilc`).
"""

from __future__ import annotations

from robotprog.ilc.filters import (
    StableInverse,
    ZeroPhaseLowpass,
    apply_inverse,
    apply_tf,
    apply_tf_matrix,
    process_force_model,
    stable_inverse,
    tf_diagonal,
    zero_phase_lowpass,
)
from robotprog.ilc.iterate import ILCResult, IterationRecord, Status, error_stats, run_ilc
from robotprog.ilc.laws import (
    arm_side_update,
    cartesian_to_joint,
    els_correction,
    els_update,
    force_measurement_error,
)
from robotprog.ilc.ltv import (
    LTVARX,
    LTVStateSpace,
    arx_from_tf,
    hat_weights,
    interpolate_arx,
    interpolate_state_space,
    path_distance,
)
from robotprog.ilc.optimal import ConvergenceCheck, NormOptimalILC, convergence_factor, norm_optimal

__all__ = [
    "LTVARX",
    "ConvergenceCheck",
    "ILCResult",
    "IterationRecord",
    "LTVStateSpace",
    "NormOptimalILC",
    "StableInverse",
    "Status",
    "ZeroPhaseLowpass",
    "apply_inverse",
    "apply_tf",
    "apply_tf_matrix",
    "arm_side_update",
    "arx_from_tf",
    "cartesian_to_joint",
    "convergence_factor",
    "els_correction",
    "els_update",
    "error_stats",
    "force_measurement_error",
    "hat_weights",
    "interpolate_arx",
    "interpolate_state_space",
    "norm_optimal",
    "path_distance",
    "process_force_model",
    "run_ilc",
    "stable_inverse",
    "tf_diagonal",
    "zero_phase_lowpass",
]
