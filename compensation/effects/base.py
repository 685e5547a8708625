"""Physical error effects as small fittable components (estimator style).

An effect declares its parameters (names, units, bounds, defaults) and the stage it acts
on, and maps a parameter vector to its deviation along a robot program:

- ``tool_pose``: twists xi : (N, 6) in the part frame (v mm, w rad), applied on the left,
  T_part_tool_actual = exp(xi) T_part_tool_nominal;
- ``tool_geometry``: change of the effective cutter radius dR : (N,) mm;
- ``cutting_force``: the wrench on the tool at its tip, (N, 6): force (N) and moment
  (N mm), part frame.

``design_matrix`` is the sensitivity of the flattened deviation to the parameters at a
parameter vector (exact for effects linear in their parameters, finite differences by
default otherwise). The base class supplies ``fit`` (bounded least squares on an observed
deviation, :mod:`compensation.effects.solver`) and ``predict``; settings live in
``__init__``, learned values end in ``_``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from compensation.effects.solver import BoundedGLS
from robotprog.execution import Engagement, ExecutionContext, compose_poses

__all__ = [
    "STAGES",
    "Effect",
    "Engagement",
    "ExecutionContext",
    "NotFittedError",
    "Param",
    "compose_poses",
    "twist_of_point_motion",
]

STAGES = ("tool_pose", "tool_geometry", "cutting_force")


class NotFittedError(RuntimeError):
    """predict() before fit() on an effect whose parameters are to be fitted."""


@dataclass(frozen=True)
class Param:
    """One parameter: name, unit (as written in files), default, (lower, upper) bounds."""

    name: str
    unit: str
    default: float
    bounds: tuple[float, float]


def twist_of_point_motion(p: np.ndarray, dp: np.ndarray, dw: np.ndarray) -> np.ndarray:
    """Left twists (N, 6) that move points p (N, 3) by dp (N, 3) and turn by dw (N, 3)
    about them: w = dw, v = dp - w x p (a twist is taken about the frame's origin)."""
    return np.hstack([dp - np.cross(dw, p), dw])


class Effect(ABC):
    """Base of all effects; subclasses set ``stage`` and ``params`` and implement
    :meth:`deviation` (and :meth:`design_matrix` when they are linear)."""

    stage: ClassVar[str]
    params: ClassVar[tuple[Param, ...]]
    linear: ClassVar[bool] = False
    # Acts only while the cutter cuts (it needs the engagement): left out of the arm's
    # measurements with the spindle off, where there is nothing for it to act on.
    cutting_only: ClassVar[bool] = False
    # Tried by default as a missing effect (``robomill diagnose`` without --candidates).
    # False for effects that one cut cannot tell from those already in the pool: they are
    # named candidates until a measurement of several experiments separates them.
    default_candidate: ClassVar[bool] = True

    @classmethod
    def variants(cls, ctx: ExecutionContext) -> list[dict]:
        """Constructor settings worth trying as a candidate on the program of ``ctx``, each
        a dict for ``cls(**setting)``: the defaults alone, unless the effect has discrete
        settings no fit can choose (a transmission error's joint and order)."""
        return [{}]

    @classmethod
    def variants_near(cls, ctx: ExecutionContext, ranked: list[dict]) -> list[dict]:
        """Settings to try after those ``ranked`` (every one tried so far, best fit
        first): a finer scan about the best; none by default."""
        return []

    @property
    def moves_still_arm(self) -> bool:
        """Whether the effect moves the tool of the still arm, the spindle off (what a
        tracker measurement of the arm sees): tool-pose effects not tied to cutting."""
        return self.stage == "tool_pose" and not self.cutting_only

    def __init__(self, **values: float) -> None:
        names = {p.name for p in self.params}
        unknown = set(values) - names
        if unknown:
            raise TypeError(
                f"{type(self).__name__} has no parameter(s) {sorted(unknown)}; "
                f"it has {sorted(names)}"
            )
        self.values = dict(values)

    # --- what subclasses provide -------------------------------------------------------
    @abstractmethod
    def deviation(self, ctx: ExecutionContext, theta: np.ndarray) -> np.ndarray:
        """The deviation along the program for parameters theta : (n_params,)."""

    def design_matrix(self, ctx: ExecutionContext, theta: np.ndarray | None = None) -> np.ndarray:
        """(deviation.size, n_params) derivative of the flattened deviation at theta
        (default: the effect's settings), by central differences unless overridden."""
        theta = self.theta if theta is None else np.asarray(theta, float)
        cols = []
        for i, p in enumerate(self.params):
            h = 1e-6 * max(1.0, abs(theta[i]), (p.bounds[1] - p.bounds[0]) * 1e-3)
            tp, tm = theta.copy(), theta.copy()
            tp[i] += h
            tm[i] -= h
            cols.append((self.deviation(ctx, tp) - self.deviation(ctx, tm)).ravel() / (2 * h))
        return np.column_stack(cols)

    # --- supplied once ----------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def theta(self) -> np.ndarray:
        """The parameter vector of the settings (defaults where not set)."""
        return np.array([self.values.get(p.name, p.default) for p in self.params], float)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.array([p.bounds[0] for p in self.params]),
            np.array([p.bounds[1] for p in self.params]),
        )

    def apply(self, ctx: ExecutionContext) -> np.ndarray:
        """The deviation with the settings' parameter values (what a world does)."""
        return self.deviation(ctx, self.theta)

    def fit(self, ctx: ExecutionContext, observed: np.ndarray) -> Effect:
        """Fit the parameters to an observed deviation (same shape as :meth:`deviation`),
        within the bounds (:class:`~compensation.effects.solver.BoundedGLS`, white noise);
        sets ``coef_``, ``residual_rms_`` and ``fit_status_``."""
        y = np.asarray(observed, float).ravel()
        lo, hi = self.bounds
        if self.linear:
            zero = np.zeros(len(self.params))
            D = self.design_matrix(ctx, zero)
            est = BoundedGLS(lo, hi).fit(D, y - self.deviation(ctx, zero).ravel())
        else:
            est = BoundedGLS(lo, hi, starts=(self.theta,)).fit(
                np.zeros((y.size, 0)),
                y,
                signature=lambda th: self.deviation(ctx, th).ravel(),
                jacobian=lambda th: self.design_matrix(ctx, th),
            )
        self.coef_ = est.coef_
        r = self.deviation(ctx, self.coef_).ravel() - y
        self.residual_rms_ = float(np.sqrt(np.mean(r**2)))
        self.fit_status_ = ("SUCCESS" if est.success_ else "FAILURE", est.message_)
        return self

    def predict(self, ctx: ExecutionContext) -> np.ndarray:
        """The deviation with the fitted parameters; raises NotFittedError before fit."""
        if not hasattr(self, "coef_"):
            raise NotFittedError(f"{type(self).__name__}.predict() before fit()")
        return self.deviation(ctx, self.coef_)

    def __repr__(self) -> str:
        vals = ", ".join(f"{k}={v:g}" for k, v in self.values.items())
        return f"{type(self).__name__}({vals})"
