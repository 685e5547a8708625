"""What to measure next when a diagnosis cannot tell its best candidates apart, or when it
reaches the floor and an effect could hide behind the model.

Each experiment of a catalogue (a denser datum scan, the datums probed again, lines
along the tool axis, a cut after a warm-up with a new cutter, cuts with the arm turned
90 and 180 degrees about the tool axis, the same cut again with a new cutter, with the
last cut's and with a new one worn in on scrap, the arm measured with the tracker at 30
poses) is simulated under each hypothesis and diagnosed together with the runs already
measured. The hypotheses: with a systematic residual, the competing candidates (the
model with each added at its fitted parameters, drawn within their uncertainty); at the
floor, "nothing more" (the model as fitted), each candidate the measurement cannot
exclude (added at values drawn within its interval there: what could hide behind the
model) and each rival of an effect a selection added, in its place. The score is the
expected probability that the right hypothesis then ranks first, the hypotheses weighted
equally (at the floor by the posterior stated there), per cost; the best is the cheapest
of those about as likely to decide as the best. Units: mm, s; costs in blanks and
minutes of probing. The method: docs/methods/diagnosis.md, "Suggesting the next
experiment".
"""

from __future__ import annotations

import multiprocessing as mp
import textwrap
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace

import numpy as np

from cam.stats import CHI3_95
from cam.threads import thread_count
from compensation.diagnose.core import Diagnosis, diagnose
from compensation.diagnose.evidence import rivals
from compensation.diagnose.profile import is_scale
from compensation.diagnose.runs import RunPoints, prepared_runs
from compensation.effects.solver import prior_precision
from compensation.experiments import Experiment, Plan, configured, histories, plan_toml
from compensation.model import build_effects
from metrology.align import MisfitError
from metrology.tracker import Tracker
from robotprog.execution import program_cut_length
from robotprog.ik import IKError

__all__ = [
    "BLANK_MINUTES",
    "COMPETING",
    "NOTHING",
    "SEPARATED_P",
    "Suggestion",
    "Swap",
    "catalogue",
    "competing",
    "draw_values",
    "floor_weights",
    "hypotheses",
    "new_runs",
    "separated",
    "suggest",
    "suggested_plan",
]

SEPARATED_P = 0.9  # a top candidate this probable with nothing confusable beside it needs no more
# The cost of a blank in minutes of probing: a free choice (a blank, its clamping and its
# cut against half an hour at the tracker); it orders experiments of different kinds.
BLANK_MINUTES = 30.0
# The default world's probing, where a suggestion has no plan to copy (its sampling).
GRID, DATUMS = (25, 7), 48
# The suggested arm measurement: 30 poses (five times the six joints' parameters of one
# kinematic error) spread 45 degrees about the cut's configuration (at 20, joint offsets
# of 0.02 mrad moved the reflectors nearly rigidly, which the tracker's placement takes
# up: measured on one pool case, first after it at 45, not at 20; the joint limits clip,
# collisions are not checked) and a reflector off the tool's axis and behind its tip,
# where a nest on the spindle housing sits (tool frame, mm): free choices, in the plan.
ARM_POSES, ARM_SPREAD, ARM_REFLECTOR = 30, 45.0, (0.0, 80.0, -150.0)
# The passes of the cut that wear a new cutter in on scrap before ``worn-cutter``'s cut: a
# free choice (ten of the blade's and the cylinder section's cuts are 0.58 and 0.71 m).
WEAR_IN_PASSES = 10


@dataclass(frozen=True)
class Suggestion:
    """One catalogued experiment scored: its key and words, the experiments it adds (one
    session of its own), blanks and probing minutes, the expected probability that the
    right hypothesis ranks first after it (``p_right``), per hypothesis the fraction of
    simulations ranking it first, and ``score`` = p_right per cost (cost: blanks plus
    probing minutes / ``BLANK_MINUTES``); ``tool_cut_mm`` what the cutter its first cut
    keeps had cut before (0 for a new cutter), the plan's key."""

    key: str
    words: str
    experiments: tuple[Experiment, ...]
    blanks: int
    probing_min: float
    p_right: float
    by_hypothesis: dict
    score: float
    failed: int = 0  # simulations whose part the alignment refused (counted as misses)
    tool_cut_mm: float = 0.0

    def as_dict(self) -> dict:
        return {
            "key": self.key,
            "words": self.words,
            "blanks": self.blanks,
            "probing_min": self.probing_min,
            "p_right": self.p_right,
            "by_hypothesis": dict(self.by_hypothesis),
            "score": self.score,
            "failed": self.failed,
            "tool_cut_mm": self.tool_cut_mm,
        }


def catalogue(
    grid=GRID, datums=DATUMS, used_mm: float = 0.0, pass_mm: float = 0.0
) -> list[tuple[str, str, tuple[Experiment, ...], float]]:
    """(key, words, experiments, tool_cut_mm) of the experiments the suggestion tries,
    each in a session of its own: cuts of a new blank with a new cutter, probed on
    ``grid`` (n_u, n_v) and ``datums`` points a datum plane unless the experiment changes
    it, and the arm measured at poses. Two keep a used cutter, ``tool_cut_mm`` (mm) what it
    had cut before: ``same-cutter`` the last cut's, ``used_mm``; ``worn-cutter`` a new one
    worn in on scrap by :data:`WEAR_IN_PASSES` passes of the cut first, ``pass_mm`` mm
    each (its path's cut length); 0 for the others."""
    base = Experiment("next", "cut", new_tool=True, n_u=grid[0], n_v=grid[1], datum_points=datums)
    kept = replace(base, new_tool=False)
    worn = WEAR_IN_PASSES * float(pass_mm)
    return [
        ("again", "the same cut on a new blank", (base,), 0.0),
        # Wear shows as its growth over one cut, which the datum frame and a constant
        # radius error partly take up; the cutter that made the first cut starts the next
        # already worn by what it cut, an offset that only wear explains.
        (
            "same-cutter",
            "the same cut on a new blank with the cutter of the last cut",
            (kept,),
            float(used_mm),
        ),
        # The offset grows with the length cut before: a rate that one cut sees at about
        # the floor shows at WEAR_IN_PASSES times it (docs/methods/diagnosis.md, "Wear").
        (
            "worn-cutter",
            f"the same cut on a new blank with a new cutter worn in first by {WEAR_IN_PASSES} "
            f"passes of it on scrap ({worn:.0f} mm cut)",
            (kept,),
            worn,
        ),
        (
            "dense-datums",
            f"a cut with the datum faces scanned densely ({4 * datums} points a face)",
            (replace(base, datum_points=4 * datums),),
            0.0,
        ),
        (
            "datums-again",
            "a cut with the datums probed again after the surface",
            (replace(base, datums_again=True),),
            0.0,
        ),
        (
            "axis-lines",
            "a cut probed along the tool axis as well (5 lines of 15 points)",
            (replace(base, axis_lines=5, axis_points=15),),
            0.0,
        ),
        (
            "warm",
            "a cut after a 60 s warm-up of the spindle and arm",
            (replace(base, warm_s=60.0),),
            0.0,
        ),
        # A spinning cutter is round, so the arm may turn freely about its axis; errors
        # fixed in the tool frame (its calibration, a tilt, a drift's offset) turn with it,
        # errors of the cutter's size (wear, runout) and of the part do not. At 90 degrees
        # a tool-frame error along the feed, which the first cut cannot see, lies along the
        # surface normal (at 30 degrees, half of it); at 180 the one across the feed
        # changes sign. Measured on two pool cases of a hidden tool frame (a tilt and wear
        # first after one cut): run, the 90-degree cut ranked the tool frame first at 0.95
        # in one, the 180-degree cut at 0.59 in the other, the 30-degree cut in neither.
        (
            "other-arm",
            "a cut with the arm turned 90 degrees about the tool axis",
            (replace(base, phi_deg=90.0),),
            0.0,
        ),
        (
            "reversed-arm",
            "a cut with the arm turned 180 degrees about the tool axis",
            (replace(base, phi_deg=180.0),),
            0.0,
        ),
        (
            "arm-poses",
            f"the arm measured with the tracker at {ARM_POSES} poses spread {ARM_SPREAD:g} "
            + "degrees, a reflector on the spindle (no cut)",
            (
                Experiment(
                    "next",
                    "arm",
                    poses=ARM_POSES,
                    spread_deg=ARM_SPREAD,
                    reflector_mm=ARM_REFLECTOR,
                ),
            ),
            0.0,
        ),
    ]


# The competing hypotheses simulated at most: with ten effects tried, three left the truth
# out in a pool case (joint offsets fourth behind a tilt, the tool frame and a drift).
COMPETING = 5
NOTHING = "nothing more"  # the hypothesis, at the floor, that the model is complete


def competing(d: Diagnosis, most: int = COMPETING) -> list:
    """The candidates the diagnosis cannot tell apart: its first and those named beside
    it (confusable with or not excluded by it), then, while they hold less than
    ``SEPARATED_P`` of the posterior, the next by evidence (a first of probability 0.44
    with nothing named beside it has rivals all the same); best first, at most
    ``most``."""
    if not d.candidates:
        return []
    top = d.candidates[0]
    beside = {n for p in d.confusable if top.name in p["pair"] for n in p["pair"]}
    out = [c for c in d.candidates if c.name == top.name or c.name in beside][:most]
    named = {c.name for c in out} - {top.name}
    out += rivals(d.candidates, named, SEPARATED_P, most - len(out))
    return sorted(out, key=d.candidates.index)


def separated(d: Diagnosis) -> bool:
    """Whether the first candidate stands alone: nothing named beside it and a posterior
    probability of at least ``SEPARATED_P`` (True also when nothing is proposed)."""
    comp = competing(d)
    return len(comp) <= 1 and (not comp or comp[0].probability >= SEPARATED_P)


@dataclass(frozen=True, eq=False)
class Swap:
    """The hypothesis, at the floor, that ``rival`` stands where the model has ``effect``:
    ``base`` the diagnosis of the model without ``effect`` with both as candidates (the
    rival's fit there is what is drawn), ``ratio`` the rival's posterior over the effect's
    there."""

    effect: str
    rival: object  # the rival's Candidate in ``base``
    base: Diagnosis
    ratio: float

    @property
    def name(self) -> str:
        return f"{self.rival.name} in place of {self.effect}"


def hypotheses(
    part, cell, runs, d: Diagnosis, *, candidates=None, dexels=(100, 15), cache=None, rivals=None
):
    """(the diagnosis the hypotheses are drawn from, [(name, a candidate, a :class:`Swap`
    or None)]) for the suggestion after diagnosis ``d`` of ``runs``: with a systematic
    residual its competing candidates (none when the first stands alone); at the floor,
    :data:`NOTHING` (None) and every candidate (``candidates``: names, default all the
    model lacks) fitted to the residual there, best BIC first: what the measurement cannot
    exclude behind the model; then, for each effect of ``rivals`` {effect of the model:
    rival names} (a selection's :attr:`Refit.rivals`), each rival in its place (a
    :class:`Swap`): a wrong effect selected leaves the residual at the floor too."""
    if d.systematic:
        return d, [] if separated(d) else [(c.name, c) for c in competing(d)]
    start = {tuple(k.split(".", 1)): v[0] for k, v in d.fitted.items()}
    floor = diagnose(
        part,
        cell,
        runs,
        d.model,
        candidates=candidates,
        check_top=False,
        rank_all=True,
        dexels=dexels,
        cache=cache,
        start=start or None,
    )
    out = [(NOTHING, None)] + [(c.name, c) for c in floor.candidates]
    for effect, names in (rivals or {}).items():
        if effect not in d.model.effects:
            continue
        without = d.model.without_effect(effect)
        base = diagnose(
            part,
            cell,
            runs,
            without,
            candidates=[effect, *names],
            check_top=False,
            rank_all=True,
            dexels=dexels,
            cache=cache,
            start={k: v for k, v in start.items() if k[0] != effect} or None,
        )
        own = next((c for c in base.candidates if c.name == effect), None)
        for c in base.candidates:
            if c.name in names and own is not None and own.probability > 0:
                sw = Swap(effect, c, base, float(c.probability / own.probability))
                out.append((sw.name, sw))
    return floor, out


def floor_weights(floor: Diagnosis, hyps) -> np.ndarray:
    """(H,) the posterior probabilities the floor's ranking ``floor`` states for the
    hypotheses ``hyps`` (:data:`NOTHING` first, then its candidates, and any
    :class:`Swap`), normalised: a swap's ``ratio`` against all that the model as it stands
    holds (the others together)."""
    swap = np.array([isinstance(c, Swap) for _, c in hyps])
    p = [
        floor.probability_model if c is None else 0.0 if s else c.probability
        for (_, c), s in zip(hyps, swap, strict=True)
    ]
    p = np.nan_to_num(np.asarray(p, float), nan=0.0)
    plain = p[~swap].sum()
    p[~swap] = p[~swap] / plain if plain > 0 else 1.0 / max((~swap).sum(), 1)
    r = np.array([c.ratio for (_, c), s in zip(hyps, swap, strict=True) if s], float)
    p[swap] = np.clip(np.nan_to_num(r, nan=0.0, posinf=1e6), 0.0, None)
    return p / p.sum()


def _hypothesis_model(d: Diagnosis, cand, rng: np.random.Generator):
    """The user's model at its fitted values with candidate ``cand`` added at values drawn
    about its fit (:func:`draw_values`); ``cand`` None: the fitted model alone; a
    :class:`Swap`: its base model with the rival drawn so."""
    if isinstance(cand, Swap):
        d, cand = cand.base, cand.rival
    fitted = {tuple(k.split(".", 1)): v[0] for k, v in d.fitted.items()}
    model = d.model.with_values(fitted) if fitted else d.model
    if cand is None:
        return model
    cls = model.effect_class(cand.name)
    values = draw_values(cand, cls, cls(**cand.settings).theta, rng)
    return model.with_effect(cand.name, settings=cand.settings, **values)


def draw_values(cand, cls, ref: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
    """{param: value} of effect class ``cls`` drawn about candidate ``cand``'s fit,
    reflected into its bounds. The size parameters (all but scales such as a time
    constant) jointly: normal with the information of the fit (``cand.covariance``
    less its uniform bounds prior) and a prior as large as the effect seen (each
    parameter's standard deviation the fitted change from ``ref`` (p,), the
    defaults, as RMS over the size parameters in units of their bounds' widths,
    times its width): a direction the measurement cannot see is drawn about as large
    as the directions it sees, and the runs' own signature stays within their noise
    (docs/methods/diagnosis.md, "Suggesting the next experiment"); a fit inside its
    noise, at least as large as the data's 95 % half-width along the direction they
    see best (what they cannot exclude behind a model at its floor). A scale
    parameter, and every parameter of a candidate without a covariance or fitted at
    its defaults: normal, the 95 % half-width / 1.96 as standard deviation."""
    names = [p.name for p in cls.params]
    lo = np.array([p.bounds[0] for p in cls.params], float)
    hi = np.array([p.bounds[1] for p in cls.params], float)
    v = np.array([cand.params[n][0] for n in names], float)
    half = np.array([max(cand.params[n][2] - cand.params[n][1], 0.0) / 2 for n in names])
    out = v + half / 1.96 * rng.standard_normal(v.size)
    size = np.array([not is_scale(p) for p in cls.params])
    C = np.asarray(cand.covariance, float)
    width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    u = (v - np.asarray(ref, float))[size] / width[size]
    tau = float(np.sqrt(np.mean(u**2))) if size.any() else 0.0
    if C.shape == (v.size, v.size) and tau > 0 and np.isfinite(C).all():
        w = width[size]
        info = np.linalg.pinv(C[np.ix_(size, size)]) - np.diag(prior_precision(lo, hi)[size])
        ev, V = np.linalg.eigh(0.5 * (info + info.T))
        # A fit inside its noise (wear at 1e-10 mm/m, interval [0, 0.22], at a floor) is no
        # size to draw about: then the prior is what the data cannot exclude along the
        # direction they see best, its 95 % half-width (in units of the widths).
        seen = float(np.linalg.eigvalsh(0.5 * (info + info.T) * np.outer(w, w)).max())
        if seen > 0:
            tau = max(tau, 1.96 / np.sqrt(seen))
        prior = 1.0 / (tau * w) ** 2
        info = (V * np.clip(ev, 0.0, None)) @ V.T + np.diag(prior)
        ev, V = np.linalg.eigh(info)
        # A positive semi-definite matrix plus the prior's diagonal has no eigenvalue below
        # the prior's least; rounding can put one there (or below zero) when the fit's
        # information is some 1e16 times the prior's or more.
        ev = np.maximum(ev, prior.min())
        out[size] = v[size] + V @ (rng.standard_normal(ev.size) / np.sqrt(ev))
    # Reflected into the bounds, not clipped: the hypothesis is of the effect present, and
    # a wear rate drawn below 0 piled on the bound would be "nothing more" again.
    out = np.where(np.isfinite(lo), lo + np.abs(out - lo), out)
    out = np.where(np.isfinite(hi), hi - np.abs(hi - out), out)
    return {n: float(x) for n, x in zip(names, np.clip(out, lo, hi), strict=True)}


def _world(part, cell, model, sigma_w: float, probe_radius: float, seed: int, arm=None):
    """A world of the model as it stands (nothing hidden), its stated path noise, and a
    tracker whose probing noise is the diagnosis's white noise ``sigma_w`` (no gross
    outliers): the reflector's own share of it ``arm`` mm (a measured arm run's stated
    noise), else half its variance (a free choice; 42 % in the default world at 2.5 m)."""
    from compensation.effects import PathRepeatability
    from compensation.sim.world import World, WorldEffect

    effects = [WorldEffect(e, False) for e in build_effects(model, part, cell)]
    if model.path_noise is not None:
        sigma, corr = model.path_noise
        effects.append(WorldEffect(PathRepeatability(corr_time=corr, sigma=sigma), False))
    T = np.eye(4)
    T[:3, 3] = (2500.0, -1500.0, 400.0)  # any pose: the alignment takes it out
    own = min(arm, sigma_w) if arm is not None else sigma_w / np.sqrt(2.0)
    probe = np.sqrt(max(sigma_w**2 - own**2, 0.0))
    tracker = Tracker(T, own * CHI3_95, 0.0, probe * CHI3_95, probe_radius)
    return World("hypothesis", tuple(effects), seed, tracker, GRID, DATUMS, (100, 15))


def keeps_cutter(exps) -> bool:
    """Whether the first cut of experiments ``exps`` goes on with the cutter used before."""
    first = next((e for e in exps if e.kind == "cut"), None)
    return first is not None and not first.new_tool


def last_cut(runs):
    """The last cut of ``runs`` (:class:`RunPoints`) with its program, or None."""
    return next((r for r in reversed(runs) if not r.arm and r.program is not None), None)


def cutter_used(part, runs) -> float:
    """The length (mm) the cutter of the last cut of ``runs`` (:class:`RunPoints` with
    their programs) has cut after it: what it had cut before (its history) and that cut."""
    last = last_cut(runs)
    if last is None:
        return 0.0
    before = 0.0 if last.history is None else last.history.cut_length
    return before + program_cut_length(last.program, part)


def new_runs(
    part, cell, world, exps, session: int, setups=None, tool_cut_mm: float = 0.0
) -> list[RunPoints]:
    """The runs (:class:`RunPoints`, labelled "next:...") the experiments ``exps`` give in
    ``world`` as a session of their own (``session``: its number); ``tool_cut_mm`` what
    the cutter had cut before, where their first cut keeps it. ``setups``: a list that
    keeps each run's (cell, program) between calls with the same experiments, so that the
    diagnosis's cache, keyed by the program, serves them again."""
    from compensation.sim.plans import run_plan

    used = float(tool_cut_mm) if keeps_cutter(exps) else 0.0
    plan = Plan("next", tuple(exps), session=session, tool_cut_mm=used)
    pr = run_plan(part, cell, world, plan)
    if setups is None:
        setups = []
    if len(setups) != len(pr.measurement.runs):  # first call: configure and keep them
        setups[:] = [
            configured(part, cell, r.experiment) if r.experiment.kind == "cut" else (cell, None)
            for r in pr.measurement.runs
        ]
    lengths = [0.0 if prog is None else program_cut_length(prog, part) for _, prog in setups]
    hs = histories(pr.measurement.runs, lengths, used)
    out = []
    for r, res, (c, prog), h in zip(pr.measurement.runs, pr.results, setups, hs, strict=True):
        if prog is None:  # an arm measurement: its poses, on the plan's clock
            out.append(RunPoints(res.poses, c, None, h, f"next:{r.label}", t0=r.start_s))
        else:
            out.append(RunPoints(res.points, c, prog, h, f"next:{r.label}"))
    return out


_WINS = None  # the scoring of one experiment, for the forked workers of _map_wins


def _forked_wins(task):
    from threadpoolctl import threadpool_limits

    key, exps, sims = task
    # One BLAS thread a worker: the workers are the parallelism, and BLAS's own threads
    # on the same cores contend with them.
    with threadpool_limits(limits=1, user_api="blas"):
        return key, _WINS(key, exps, [], sims, tell=lambda _msg: None)


def _map_wins(wins, tasks, say):
    """(key, wins(key, exps, kept, sims)) of each task (key, exps, kept, sims), in the
    tasks' order: on :func:`cam.threads.thread_count` forked processes when there are
    more than one (each inherits the measured runs, the hypotheses and the diagnosis's
    cache; a worker configures its experiment anew), else here, the setups kept. The
    scores do not depend on it: every simulation's draws and seeds are its own."""
    global _WINS
    n = min(thread_count(), len(tasks))
    if n <= 1 or "fork" not in mp.get_all_start_methods():
        for key, exps, kept, sims in tasks:
            yield key, wins(key, exps, kept, sims)
        return
    _WINS = wins
    try:
        with ProcessPoolExecutor(n, mp_context=mp.get_context("fork")) as ex:
            futures = [ex.submit(_forked_wins, (k, e, sims)) for k, e, _, sims in tasks]
            for fut in as_completed(futures):
                say(f"{fut.result()[0]}: done")
            results = [f.result() for f in futures]
    finally:
        _WINS = None
    yield from results


def suggest(
    part,
    cell,
    points,
    d: Diagnosis,
    *,
    seeds: int = 2,
    dexels=(100, 15),
    dt: float = 2.0,
    keys=None,
    candidates=None,
    rivals=None,
    progress=None,
) -> list[Suggestion]:
    """The catalogued experiments (``keys``: a subset by key) scored for diagnosis ``d``
    of ``points`` (a PointSet or the runs of a measurement), each simulated under each of
    the :func:`hypotheses` (``seeds`` times each of ``COMPETING``'s worth, at least once
    each) and diagnosed with the runs measured (the hypotheses' candidates only, the
    linearised ranking). Best first: those whose ``p_right`` is within one simulation of
    the highest are simulated as often again, and the best score among those of them
    with the highest ``p_right`` leads. ``dt`` s per probed point; ``candidates``: the
    names looked for behind a model at its floor. Empty when the first candidate stands
    alone. ``rivals``: {effect of the model: rival names}, a selection's
    :attr:`Refit.rivals` (at the floor, each rival in its effect's place is a hypothesis
    too)."""
    say = progress or (lambda _msg: None)
    runs = prepared_runs(part, cell, points)
    cache: dict = {}
    say("hypotheses")
    base, hyps = hypotheses(
        part, cell, runs, d, candidates=candidates, dexels=dexels, cache=cache, rivals=rivals
    )
    if len(hyps) < 2:
        return []
    names = [h for h, c in hyps if c is not None and not isinstance(c, Swap)]
    # Equal weights over the competing candidates the data cannot exclude: the BIC
    # posteriors are overconfident at the top (docs/methods/diagnosis.md, "Probabilities"),
    # and telling the competitors apart is the point. At the floor the posterior stated
    # there: of nine candidates behind a model, one may fit some of what is left (wear at
    # 0.21 beside "nothing more" at 0.51) and most nothing (six below 0.01); weighted
    # equally, the arm's poses, which would see three calibration errors none of which
    # the data hint at, outscored the worn cutter that would see the wear. The simulations
    # a hypothesis: the budget of COMPETING hypotheses spread over more (the floor's), so
    # the cost stays bounded.
    weights = np.full(len(hyps), 1.0 / len(hyps))
    if hyps[0][1] is None:
        weights = floor_weights(base, hyps)
    per = max(1, seeds * COMPETING // len(hyps)) if len(hyps) > COMPETING else seeds
    radius = runs[0].points.probe_radius
    sigma_w = float(d.noise.get("white_sigma_mm", d.floor))
    if len(runs) > 1:  # the first run's: a stack of runs states their mean
        sigma_w = float(d.internals["noise"].parts[0].sigma)
    stated = [r.measurement.stated_sigma() for r in runs if r.arm]
    arm = next((s for s in stated if s is not None), None)
    used = cutter_used(part, runs)
    entries = catalogue(used_mm=used, pass_mm=program_cut_length(last_cut(runs).program, part))
    cut_before = {k: mm for k, _, _, mm in entries}

    def wins(key, exps, kept, sims, tell=say) -> tuple[dict, int] | None:
        """({hypothesis: simulations ranking it right}, failed) of experiment ``exps``
        over simulations ``sims`` of every hypothesis; None when the cell cannot run it."""
        won, failed = {}, 0
        for h_idx, (hname, cand) in enumerate(hyps):
            won[hname] = 0
            for s in sims:
                tell(f"{key}: if {hname} ({s + 1}/{sims[-1] + 1})")
                # The same draws and noise for every experiment (common random numbers):
                # their scores differ by what the experiments see, not by the draws.
                seed = int(np.random.SeedSequence((2026, h_idx, s)).generate_state(1)[0])
                rng = np.random.default_rng(seed)
                model_h = _hypothesis_model(base, cand, rng)
                world = _world(part, cell, model_h, sigma_w, radius, seed % (2**31), arm)
                try:
                    new = new_runs(
                        part,
                        cell,
                        world,
                        exps,
                        session=1 + s,
                        setups=kept,
                        tool_cut_mm=cut_before[key],
                    )
                except IKError:  # an arm configuration the cell cannot reach
                    return None
                # A swap: the model without its effect, the effect among the candidates.
                swap = cand if isinstance(cand, Swap) else None
                try:
                    dd = diagnose(
                        part,
                        cell,
                        [*runs, *new],
                        d.model if swap is None else swap.base.model,
                        candidates=names
                        if swap is None
                        else list(dict.fromkeys([*names, swap.rival.name, swap.effect])),
                        check_top=False,
                        dexels=dexels,
                        cache=cache,
                    )
                except MisfitError:
                    # A draw the data hardly constrain (a wide interval) cut a part the
                    # alignment refuses: a simulation that tells nothing, counted a miss.
                    failed += 1
                    continue
                if cand is None:  # the model complete: nothing systematic left
                    won[hname] += not dd.systematic
                else:
                    right = hname if swap is None else swap.rival.name
                    won[hname] += bool(dd.candidates) and dd.candidates[0].name == right
        return won, failed

    def scored(key, words, exps, won, failed, n) -> Suggestion:
        hits = {h: won[h] / n for h, _ in hyps}
        p = float(sum(w * hits[h] for w, (h, _) in zip(weights, hyps, strict=True)))
        cuts = [e for e in exps if e.kind == "cut"]
        n_points = sum(
            (e.n_u or GRID[0]) * (e.n_v or GRID[1])
            + e.axis_lines * e.axis_points
            + len(part.datums) * (e.datum_points or DATUMS) * (2 if e.datums_again else 1)
            for e in cuts
        )
        arm_s = sum(e.poses * e.dwell_s for e in exps if e.kind == "arm")
        minutes = (n_points * dt + arm_s) / 60.0
        # The wear-in's scrap counted as a blank (its minutes of cutting are not counted).
        blanks = len(cuts) + (key == "worn-cutter")
        cost = blanks + minutes / BLANK_MINUTES
        return Suggestion(
            key, words, exps, blanks, minutes, p, hits, p / cost, failed, cut_before[key]
        )

    done = {}  # key: (words, experiments, setups kept, wins, failed)
    first = [(k, w, e) for k, w, e, _ in entries if keys is None or k in keys]
    kept = {k: [] for k, _, _ in first}
    for key, got in _map_wins(wins, [(k, e, kept[k], list(range(per))) for k, _, e in first], say):
        if got is not None:  # else not feasible in this cell
            words, exps = next((w, e) for k, w, e in first if k == key)
            done[key] = (words, exps, kept[key], *got)
    out = [scored(k, w, e, won, f, per) for k, (w, e, _, won, f) in done.items()]
    # The cheapest of those about as likely to decide as the best: within one simulation
    # of it (the scores' resolution, a candidate's largest weight a simulation: a tenth of
    # the score at two simulations for each of five hypotheses equally weighted; "nothing
    # more" is right in nearly every simulation of every experiment), those are
    # simulated as often again, and of them the cheapest of
    # the best at that resolution. A cheap experiment that decides less often is no
    # bargain when the question stays open after it.
    step = max(w for (_, c), w in zip(hyps, weights, strict=True) if c is not None) / per
    best = max((s.p_right for s in out), default=0.0)
    close = [s.key for s in out if s.p_right >= best - step - 1e-9]
    if len(close) > 1:
        again = [(k, done[k][1], done[k][2], list(range(per, 2 * per))) for k in close]
        for key, got in _map_wins(wins, again, say):
            if got is None:  # a draw of poses the cell cannot reach: the first round stands
                continue
            words, exps, _, won, failed = done[key]
            won = {h: won[h] + got[0][h] for h in won}
            out = [s for s in out if s.key != key]
            out.append(scored(key, words, exps, won, failed + got[1], 2 * per))
        best = max(s.p_right for s in out if s.key in close)
        step = 0.0
    out.sort(key=lambda s: (s.key not in close, s.p_right < best - step - 1e-9, -s.score, s.key))
    return out


def suggested_plan(best: Suggestion, session: int = 1) -> str:
    """The text of ``suggested_plan.toml``: the best suggestion as a plan of its own
    session, with why in its comment."""
    hyps = [h for h in best.by_hypothesis if h != NOTHING]
    if NOTHING in best.by_hypothesis:
        why_open = (
            "the model leaves no systematic residual, but an effect could hide behind it "
            f"({', '.join(hyps)})"
        )
    else:
        why_open = f"{', '.join(hyps)} fit the measurement about as well"
    many = len(best.experiments) > 1
    exps = tuple(
        replace(e, name=f"{best.key}-{i + 1}" if many else best.key)
        for i, e in enumerate(best.experiments)
    )
    plan = Plan(
        f"suggested-{best.key}",
        exps,
        description=best.words,
        session=session,
        tool_cut_mm=best.tool_cut_mm,
    )
    why = (
        f"Suggested by robomill diagnose: {why_open}. "
        f"{best.words[0].upper() + best.words[1:]}: in simulation the right one then ranks "
        f"first with probability {best.p_right:.2f} "
        f"({best.blanks} blank{'s' if best.blanks > 1 else ''}, "
        f"{best.probing_min:.0f} min of probing). Run it "
        "(robomill simulate --plan, or on the cell), then diagnose "
        "the measurements together: robomill diagnose OLD NEW/measurement.toml ..."
    )
    return plan_toml(plan, "\n".join(textwrap.wrap(why, 88)))
