"""System identification on sampled signals: excitation, ARX, FIR, subspace, frequency response.

The toolbox the offline ILC laws use on identified models. Everything here works on plain
arrays and never imports the robot model.

Conventions (fixed, the ILC code relies on them):

- A discrete SISO transfer function is ``(b, a)``: coefficient arrays in powers of z^-1,
  exactly ``scipy.signal.lfilter(b, a, u)``, ``a[0] == 1``. An input delay nk is nk leading
  zeros in ``b``.
- A state-space model is ``(A, B, C, D)``: x[t+1] = A x[t] + B u[t], y[t] = C x[t] + D u[t];
  the sample time ``dt`` (s) travels alongside.
- Signals are (N,) for one channel or (N, m) for m channels, sampled every ``dt`` seconds.
  Several experiments are passed as a list of such arrays (``u=[u1, u2]``, ``y=[y1, y2]``);
  no regressor or Hankel column then straddles two experiments.

Every estimator returns a frozen result holding what is needed to trust it (residual
variance, parameter covariance and/or the condition number of its regression, singular
values) and raises ``ValueError`` naming the argument at fault for bad shapes or too little
data. Frequencies are in Hz throughout.

The modules, whose public names are all re-exported here: :mod:`.signals` (excitation),
:mod:`.models` (simulation, prediction, frequency responses, poles), :mod:`.regression`
(ARX, FIR), :mod:`.subspace` (N4SID) and :mod:`.etfe` (periodic excitation).
"""

from __future__ import annotations

from robotprog.ident.etfe import ETFE, etfe_periodic
from robotprog.ident.models import (
    Resonance,
    freqresp_ss,
    freqresp_tf,
    nrmse_fit,
    pole_frequency_damping,
    poles,
    predict,
    resonances,
    simulate,
)
from robotprog.ident.regression import FIR_KINDS, ARXResult, FIRResult, arx, fir
from robotprog.ident.signals import Chirp, Multisine, chirp, multisine
from robotprog.ident.subspace import SubspaceResult, n4sid

__all__ = [
    "ETFE",
    "FIR_KINDS",
    "ARXResult",
    "Chirp",
    "FIRResult",
    "Multisine",
    "Resonance",
    "SubspaceResult",
    "arx",
    "chirp",
    "etfe_periodic",
    "fir",
    "freqresp_ss",
    "freqresp_tf",
    "multisine",
    "n4sid",
    "nrmse_fit",
    "pole_frequency_damping",
    "poles",
    "predict",
    "resonances",
    "simulate",
]
