"""The iteration loop of any law: the error per iteration and a stop with a reason."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from robotprog.ilc._common import as2d
from robotprog.ilc.optimal import ConvergenceCheck

__all__ = ["ILCResult", "IterationRecord", "Status", "error_stats", "run_ilc"]


class Status(StrEnum):
    """COMPLETED: all iterations ran; CONVERGED: the error reached the tolerance;
    DIVERGED: the error grew beyond the tolerance (the best input is returned);
    NOT_MONOTONE: the given convergence factor is >= 1, nothing was run."""

    COMPLETED = "COMPLETED"
    CONVERGED = "CONVERGED"
    DIVERGED = "DIVERGED"
    NOT_MONOTONE = "NOT_MONOTONE"


@dataclass(frozen=True, eq=False)
class IterationRecord:
    """Error of one run: rms and max over all axes, per-axis rms and max (m,)."""

    iteration: int
    rms: float
    max: float
    rms_axis: np.ndarray
    max_axis: np.ndarray


def error_stats(e, iteration: int = 0) -> IterationRecord:
    """RMS and max |e| of an error (N,) or (N, m), overall and per axis."""
    e2, _ = as2d(e)
    a = np.abs(e2)
    return IterationRecord(iteration, float(np.sqrt(np.mean(e2**2))), float(a.max()),
                           np.sqrt(np.mean(e2**2, axis=0)), a.max(axis=0))  # fmt: skip


@dataclass(frozen=True, eq=False)
class ILCResult:
    """u : the best input (lowest RMS error) of the runs; e : its error; best : its
    iteration; history : one record per run (run 0 is u0); inputs, errors : every run's;
    status, message : why the iteration stopped."""

    u: np.ndarray
    e: np.ndarray
    best: int
    history: tuple[IterationRecord, ...]
    inputs: tuple[np.ndarray, ...]
    errors: tuple[np.ndarray, ...]
    status: Status
    message: str

    @property
    def ok(self) -> bool:
        return self.status in (Status.COMPLETED, Status.CONVERGED)

    @property
    def rms(self) -> np.ndarray:
        return np.array([h.rms for h in self.history])


def run_ilc(
    plant_step: Callable[[np.ndarray], np.ndarray],
    update: Callable[[np.ndarray, np.ndarray], np.ndarray],
    u0,
    r,
    iterations: int,
    *,
    growth_tol: float = 0.05,
    atol: float = 0.0,
    sigma: float | ConvergenceCheck | None = None,
) -> ILCResult:
    """Iterate an ILC law: run the plant, measure, update the input.

    plant_step(u) -> y : the measured output (N, m) for input u (a simulation or a real
    run); the error is e = r - y. update(u, e) -> u+ : one of the laws (e.g.
    ``lambda u, e: ilc.update(u, e, q)``). u0 : the first input; r : (N, m) reference;
    iterations : number of updates. Stops early with DIVERGED when the RMS error exceeds
    (1 + growth_tol) times the best so far (returning the best input, not the last), with
    CONVERGED when it falls to ``atol``, and does not start (NOT_MONOTONE) when ``sigma``
    (the monotone-convergence quantity, a number or a :class:`ConvergenceCheck`) is >= 1.
    """
    u = np.asarray(u0, float)
    r = np.asarray(r, float)
    if sigma is not None:
        s = sigma.sigma if isinstance(sigma, ConvergenceCheck) else float(sigma)
        if not s < 1.0:
            e = r - plant_step(u)
            return ILCResult(u, e, 0, (error_stats(e, 0),), (u,), (e,), Status.NOT_MONOTONE,
                             f"sigma_max(Q(I - L G)) = {s:.6g} >= 1: monotone convergence "
                             "is not guaranteed; not iterating")  # fmt: skip
    inputs, errors, history = [], [], []
    status, message = Status.COMPLETED, f"{iterations} iterations"
    for k in range(iterations + 1):
        e = r - plant_step(u)
        rec = error_stats(e, k)
        inputs.append(u)
        errors.append(e)
        history.append(rec)
        best = min(history, key=lambda h: h.rms)
        if rec.rms > (1.0 + growth_tol) * best.rms:
            status = Status.DIVERGED
            message = (f"RMS error grew to {rec.rms:.4g} at iteration {k}, more than "
                       f"{growth_tol:.0%} above the best {best.rms:.4g} (iteration "
                       f"{best.iteration}); stopped and kept the best input")  # fmt: skip
            break
        if rec.rms <= atol:
            status, message = Status.CONVERGED, f"RMS error {rec.rms:.4g} <= {atol:g}"
            break
        if k < iterations:
            u = np.asarray(update(u, e), float)
    b = min(range(len(history)), key=lambda i: history[i].rms)
    return ILCResult(inputs[b], errors[b], b, tuple(history), tuple(inputs), tuple(errors),
                     status, message)  # fmt: skip
