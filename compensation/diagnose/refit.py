"""Add and refit: the model diagnosed with each added effect in turn, refitted through
full re-simulation (how the error falls step by step)."""

from __future__ import annotations

from dataclasses import dataclass, field

from compensation.diagnose.candidates import CHECK_BIC
from compensation.diagnose.core import Diagnosis, diagnose
from compensation.diagnose.runs import prepared_runs
from compensation.model import Model
from metrology.report import measure
from robotprog.program import nominal_program

__all__ = [
    "SELECT_EVIDENCE",
    "SELECT_STEPS",
    "SWAP_RIVALS",
    "Refit",
    "add_and_refit",
    "proposal",
    "select_effects",
    "swap_rivals",
]

SELECT_STEPS = 4  # effects added at most by select_effects
# The posterior at which the selection adds the first candidate when the verdict names
# none: one effect of two that neither explains alone (a gravity deflection beside
# backlash, seen by a cut and an arm run: p 1.00, the cut's pattern up and the arm's
# lack of fit still at the z's cap after it alone) is no missing effect, but the evidence
# is decisive. The same bar as a verdict that stands alone (``suggest.SEPARATED_P``).
SELECT_EVIDENCE = 0.9


@dataclass(frozen=True, eq=False)
class Refit:
    """Diagnoses of the model and of the model after each step, in order; ``added`` names
    each step: the effect it added (add and refit, a selection's forward step) or "drop
    NAME" (a selection's backward step); ``rivals`` {effect of the last model added on the
    way: its rivals (:func:`swap_rivals`) where it was proposed and, in a selection, in
    the last ranking of the model without it; none in the model}: what could stand in its
    place (the suggestion's hypotheses at the floor)."""

    steps: tuple[Diagnosis, ...]
    added: tuple[str, ...]
    rivals: dict = field(default_factory=dict)

    def table(self) -> list[dict]:
        """One row a step: the model's name, the step ("" first: the effect added, or "drop
        NAME"), the residual's RMS (mm), Moran Z and datum-frame offset z, whether it is
        systematic."""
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
    points, common = _prepared(part, cell, points, kw)
    steps = [diagnose(part, cell, points, model, **common)]
    current = model
    for name in add:
        current = current.with_effect(name, settings=steps[-1].settings_for(name))
        start = steps[-1].start_for(name)
        steps.append(diagnose(part, cell, points, current, start=start, **common))
    return Refit(tuple(steps), tuple(add), _rivals(current, dict(zip(add, steps, strict=False))))


def _rivals(model: Model, proposed_at: dict, dropped=()) -> dict[str, tuple[str, ...]]:
    """{effect of ``model`` in ``proposed_at``: its :func:`swap_rivals` in the diagnosis
    that proposed it, less the effects in the model and ``dropped``} (those with any)."""
    out = {}
    for name, where in proposed_at.items():
        if name in model.effects:
            rs = [
                r for r in swap_rivals(where, name) if r not in model.effects and r not in dropped
            ]
            if rs:
                out[name] = tuple(rs)
    return out


def _prepared(part, cell, points, kw: dict):
    """(points, keyword arguments) for several diagnoses of the same data: the program and
    the measurement made once (for the runs of a measurement, each run's), with ``kw``."""
    program, meas = kw.pop("program", None), kw.pop("measurement", None)
    if isinstance(points, (list, tuple)):
        return prepared_runs(part, cell, points), dict(kw)
    program = program or nominal_program(part, cell)
    meas = meas or measure(part, points)
    return points, dict(program=program, measurement=meas, **kw)


def proposal(d: Diagnosis) -> str | None:
    """The effect a selection adds after diagnosis ``d``: none at the floor; the verdict's
    missing effect (explained or partly); else the first candidate when it lowers the BIC
    with a posterior of at least ``SELECT_EVIDENCE`` (by evidence: several effects that
    neither explains alone)."""
    if not d.systematic:
        return None
    if d.proposed is not None:
        return d.proposed
    top = d.candidates[0] if d.candidates else None
    if top is not None and top.delta_bic < 0 and top.probability >= SELECT_EVIDENCE:
        return top.name
    return None


def select_effects(part, cell, points, model: Model, *, max_steps: int = SELECT_STEPS, **kw):
    """Forward selection with a backward check: while the diagnosis finds a systematic
    residual and :func:`proposal` names an effect, add it (refitted as in
    :func:`add_and_refit`); after each addition, drop any effect added earlier whose
    removal does not raise the model's BIC (the data do not need it once the new one is
    in). When nothing more is proposed, each added effect is tried against its rivals
    (:func:`swap_rivals`) where it was proposed and in the ranking of the model without
    it (the effects added since may have taken up what it stood for), alone or with one of
    the first candidates of the model with the rival in its place beside it
    (:func:`_best_swap`): what lowers the BIC the most is added, the effect dropped and the
    backward check made again, and the steps go on from there. Stops at the floor, when nothing is
    proposed and no swap helps, when the proposal was dropped before, or after
    ``max_steps`` additions (and as many swaps). Returns the path as a :class:`Refit`
    (``added``: "NAME" or "drop NAME" per step; ``rivals`` from both rankings)."""
    points, common = _prepared(part, cell, points, kw)
    steps = [diagnose(part, cell, points, model, **common)]
    actions: list[str] = []
    current, added, dropped = model, [], set()
    proposed_at: dict[str, Diagnosis] = {}  # the diagnosis that proposed each added effect
    without: dict[str, Diagnosis] = {}  # the last ranking of the model without each
    quick = {**common, "candidates": [], "check_top": False}  # the model's fit alone
    ranking = {**common, "check_top": False, "rank_all": True}  # the linearised ranking

    def add(name: str, last: Diagnosis, start=None) -> None:
        nonlocal current
        current = current.with_effect(name, settings=last.settings_for(name))
        start = last.start_for(name) if start is None else start
        steps.append(diagnose(part, cell, points, current, start=start, **common))
        actions.append(name)
        added.append(name)
        proposed_at[name] = last

    def drop(earlier: str, start) -> None:
        nonlocal current
        current = current.without_effect(earlier)
        added.remove(earlier)
        dropped.add(earlier)
        steps.append(diagnose(part, cell, points, current, start=start, **common))
        actions.append(f"drop {earlier}")

    def backward() -> None:
        for earlier in added[:-1]:
            start = _fitted_start(steps[-1], exclude=earlier)
            less = current.without_effect(earlier)
            if diagnose(part, cell, points, less, start=start, **quick).bic <= steps[-1].bic:
                drop(earlier, start)

    swaps = 0
    while len(added) < max_steps:
        last = steps[-1]
        name = proposal(last)
        if name is not None and name not in dropped:
            add(name, last)
            backward()
            continue
        # Nothing more to add: would a rival do better in an added effect's place?
        if swaps >= max_steps:
            break
        for earlier in added:
            start = _fitted_start(last, exclude=earlier)
            less = current.without_effect(earlier)
            without[earlier] = diagnose(part, cell, points, less, start=start, **ranking)
        path = (added, proposed_at, dropped, without)
        swap = _best_swap(part, cell, points, last, path, quick, ranking)
        if swap is None:
            break
        swaps += 1
        earlier, chosen = swap
        for rival, where in chosen:
            start = {**_fitted_start(steps[-1], exclude=earlier), **(where.start_for(rival) or {})}
            add(rival, where, start)
        drop(earlier, _fitted_start(steps[-1], exclude=earlier))
        backward()
    rivals = _rivals(current, proposed_at, dropped)
    for name, rs in _rivals(current, without, dropped).items():
        rivals[name] = tuple(dict.fromkeys([*rivals.get(name, ()), *rs]))
    return Refit(tuple(steps), tuple(actions), rivals)


SWAP_RIVALS = 3  # rivals tried in an added effect's place at most
SWAP_NEXT = 2  # candidates tried beside a rival in an added effect's place


def swap_rivals(d: Diagnosis, name: str, most: int = SWAP_RIVALS) -> list[str]:
    """The rivals of effect ``name`` in diagnosis ``d`` (where it was proposed): the
    candidates named beside it (confusable, not excluded, probable) and those whose BIC
    was within ``CHECK_BIC`` of its own there (a rival far behind where the effect was
    proposed does not fit in its place), best BIC first, at most ``most``."""
    beside = {n for p in d.confusable if name in p["pair"] for n in p["pair"]} - {name}
    own = next((c.bic for c in d.candidates if c.name == name), None)
    return [
        c.name
        for c in d.candidates
        if c.name != name and (c.name in beside or (own is not None and c.bic - own < CHECK_BIC))
    ][:most]


def _best_swap(part, cell, points, last: Diagnosis, path, quick, ranking):
    """(effect, ((rival, ranking),) or ((rival, ranking), (next, ranking))) whose swap
    lowers the BIC of ``last`` (the current model's diagnosis) the most, each effect with
    the ranking it was taken from; None when none does. ``path`` = (the added effects,
    {effect: the diagnosis that proposed it}, the dropped effects, {effect: the ranking of
    the model without it}); the rivals those of either ranking, each refitted from the
    model's fit less the effect and from its own fit in the model without it; with each
    rival in place, the first ``SWAP_NEXT`` of that model's ranking are tried beside it
    too (an effect added first can stand for two others each of which alone fits worse
    than it: a tool frame for a drift's steady offset and a runout's radius change, the
    runout not among its rivals at all). ``quick`` and ``ranking``: the keywords of a fit
    alone and of a linearised ranking."""
    added, proposed_at, dropped, without = path
    current = last.model
    tries = [
        (earlier, rival)
        for earlier in added
        for rival in dict.fromkeys(
            [*swap_rivals(proposed_at[earlier], earlier), *swap_rivals(without[earlier], earlier)]
        )
        if rival not in current.effects and rival not in dropped
    ]
    if not tries:
        return None
    # The model refitted from its own fit, as each swap is: no swap wins by its start.
    again = diagnose(part, cell, points, current, start=_fitted_start(last, exclude=""), **quick)
    best, best_bic = None, min(last.bic, again.bic)
    for earlier, rival in tries:
        where = without[earlier]
        model = current.without_effect(earlier).with_effect(
            rival, settings=where.settings_for(rival)
        )
        start = {**_fitted_start(last, exclude=earlier), **(where.start_for(rival) or {})}
        swapped = diagnose(part, cell, points, model, start=start, **ranking)
        if swapped.bic < best_bic:
            best, best_bic = (earlier, ((rival, where),)), swapped.bic
        nexts = [
            c.name
            for c in swapped.candidates
            if c.delta_bic < 0 and c.name not in (earlier, *dropped)
        ][:SWAP_NEXT]
        for name in nexts:
            pair = model.with_effect(name, settings=swapped.settings_for(name))
            begin = {**_fitted_start(swapped, exclude=""), **(swapped.start_for(name) or {})}
            b = diagnose(part, cell, points, pair, start=begin, **quick).bic
            if b < best_bic:
                best, best_bic = (earlier, ((rival, where), (name, swapped))), b
    return best


def _fitted_start(d: Diagnosis, exclude: str) -> dict[tuple[str, str], float]:
    """{(effect, param): value} of the fitted parameters of diagnosis ``d``, less those of
    effect ``exclude``: where the model without it starts its refit."""
    out = {}
    for key, (value, _, _) in d.fitted.items():
        effect, param = key.split(".", 1)
        if effect != exclude:
            out[(effect, param)] = float(value)
    return out
