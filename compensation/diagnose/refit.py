"""Add and refit: the model diagnosed with each added effect in turn, refitted through
full re-simulation (how the error falls step by step)."""

from __future__ import annotations

from dataclasses import dataclass

from compensation.diagnose.core import Diagnosis, diagnose
from compensation.model import Model
from metrology.report import measure
from robotprog.program import nominal_program

__all__ = ["Refit", "add_and_refit"]


@dataclass(frozen=True, eq=False)
class Refit:
    """Diagnoses of the model and of the model with each added effect, in order."""

    steps: tuple[Diagnosis, ...]
    added: tuple[str, ...]

    def table(self) -> list[dict]:
        """One row a step: the model's name, the effect added ("" first), the residual's RMS
        (mm), Moran Z and datum-frame offset z, whether it is systematic."""
        return [
            {
                "model": d.model.name,
                "added": a,
                "rms_mm": d.rms,
                "moran_z": d.moran_z,
                "offset_z": d.offset_z,
                "systematic": d.systematic,
            }
            for d, a in zip(self.steps, ("", *self.added), strict=True)
        ]


def add_and_refit(part, cell, points, model: Model, add, **kw) -> Refit:
    """Diagnose ``model``, then the model with each effect of ``add`` added in turn (all
    its parameters "fit", jointly with the model's), each refitted through full
    re-simulation: how the error falls step by step. An added effect's refit starts from
    its fit in the step before (:meth:`Diagnosis.start_for`: the ranking's, or one made on
    that step's contact map), the model's own parameters from their defaults."""
    program = kw.pop("program", None) or nominal_program(part, cell)
    meas = kw.pop("measurement", None) or measure(part, points)
    steps = [diagnose(part, cell, points, model, program=program, measurement=meas, **kw)]
    current = model
    for name in add:
        current = current.with_effect(name)
        start = steps[-1].start_for(name)
        steps.append(
            diagnose(
                part, cell, points, current, program=program, measurement=meas, start=start, **kw
            )
        )
    return Refit(tuple(steps), tuple(add))
