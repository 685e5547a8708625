"""The diagnosis as a sequence of steps: observe the measured points, predict the model
(its "fit" parameters refined by full re-simulation), compare, find where it fails, rank
the candidate effects, tell which the measurement cannot separate, conclude
(:func:`diagnose`; units mm, s, rad, N; part frame; errors + = material left).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from compensation.diagnose.arm import arm_map, arm_noise, arm_predict, arm_sigma
from compensation.diagnose.candidates import (
    Candidate,
    candidate_names,
    check_best,
    fit_candidate,
    rank_candidates,
)
from compensation.diagnose.contact import (
    ContactMap,
    Prediction,
    StackedContactMap,
    contact_map,
    predict,
)
from compensation.diagnose.evidence import (
    Z_CRIT,
    bic,
    confusable_pairs,
    interval,
    posterior,
    probable_pairs,
    verdict,
)
from compensation.diagnose.noise import (
    NoiseModel,
    StackedNoise,
    moran_z,
    noise_covariance,
    point_noise,
    tracker_sigma,
)
from compensation.diagnose.outliers import rejected_points
from compensation.diagnose.profile import is_scale, scale_profile
from compensation.diagnose.runs import (
    Observation,
    RunPoints,
    block_diag,
    run_figures,
    run_hint_key,
    run_slices,
    setups_of,
    stack_observations,
)
from compensation.diagnose.words import failing_regions, orientation, rejection_words
from compensation.effects.solver import BoundedGLS
from compensation.model import Model, build_effects
from metrology.moran import block_weights, inverse_distance_weights

__all__ = [
    "Comparison",
    "Diagnosis",
    "ModelFit",
    "compare",
    "diagnose",
    "fit_model",
]


NOISE_FLOOR_NOTE = (
    "the point noise (with a stated path repeatability, the tracker's noise on the datum "
    "faces and the path wander's normal part; else the decomposition's random sigma) and "
    "the datum frame's error (RMS over the points) in quadrature"
)


@dataclass(frozen=True, eq=False)
class Diagnosis:
    """The comparison of a model with a measurement.

    Arrays over the n valid measured points (a spread subset of :data:`DIAGNOSE_POINTS` of
    them when there are more: ``valid_points`` counts them all): uv (n, 2), xyz (n, 3)
    aligned ball centres, part frame, mm; measured, predicted (with the model's fitted
    parameters), residual (n,) mm. rms, max_abs : of the residual, mm; fit_percent :
    100 (1 - |r| / |y - mean y|) (NRMSE fit); moran_z, z_critical : residual-corrected Moran Z of
    the residual and its one-sided critical value; offset_z : the residual along the datum
    frame's directions against the frame's error (one-sided z); regions : where it fails
    (:func:`compensation.diagnose.words.failing_regions`); candidates : ranked
    :class:`Candidate` (best BIC first); confusable : pairs {"pair", "kind", "correlation",
    "suggestion"}; floor : the non-repeatable floor (mm) and its parts in ``noise``;
    systematic : whether a systematic residual is left; proposed : the candidate that
    explains it (or None); verdict : the conclusion in words; fitted : the model's "fit"
    parameters {"Type.param": (value, lo95, hi95)}; rejected : the points the measurement
    rejected as gross outliers (left out of everything above) and rejection_regions : where
    they cluster in space, a failure of the model rather than outliers
    (:mod:`compensation.diagnose.outliers`); runs : per run of a measurement of several
    (label, points, residual RMS, floor, datum offset z; empty for one), the arrays holding
    the runs' points one after another; regions and field_grid are the first run's.
    """

    model: Model
    uv: np.ndarray
    xyz: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    residual: np.ndarray
    rms: float
    max_abs: float
    fit_percent: float
    moran_z: float
    z_critical: float
    regions: tuple[dict, ...]
    candidates: tuple[Candidate, ...]
    verdict: str
    offset_z: float = 0.0
    confusable: tuple[dict, ...] = ()
    floor: float = float("nan")
    rms_in_frame: float = float("nan")
    noise: dict = field(default_factory=dict)
    systematic: bool = False
    proposed: str | None = None
    explained: bool = False
    fitted: dict = field(default_factory=dict)
    field_grid: tuple | None = None  # (u (a,), v (b,), field (a, b) mm, significant (a, b))
    timings: dict = field(default_factory=dict)
    internals: dict = field(default_factory=dict, repr=False)  # contact map, noise model
    valid_points: int = 0  # the measurement's valid points (0: as many as the arrays hold)
    rejected: tuple[dict, ...] = ()  # gross outliers (outliers.rejected_points), not fitted
    rejection_regions: tuple[dict, ...] = ()  # where the rejections cluster (with "text")
    probability_model: float = float("nan")  # P(nothing missing) beside the candidates'
    bic: float = float("nan")  # of the model's fit (its free parameters counted)
    runs: tuple[dict, ...] = ()  # per run of a measurement of several (runs.run_figures)

    @property
    def on_surface(self) -> np.ndarray:
        """(n,) bool: the rows that are measured surface points (an arm run's rows are its
        poses' coordinates: uv and xyz zero there)."""
        if not any(r.get("kind") == "arm" for r in self.runs):
            return np.ones(self.residual.size, bool)
        return np.concatenate([np.full(r["points"], r.get("kind") != "arm") for r in self.runs])

    @property
    def subset(self) -> bool:
        """Whether the arrays hold a spread subset of the valid points."""
        return self.valid_points > self.residual.size

    def settings_for(self, name: str) -> dict:
        """The constructor settings effect ``name`` gets when it is added after this
        diagnosis: its ranked variant's (``Candidate.settings``), else none (the
        effect's defaults)."""
        return next((dict(c.settings) for c in self.candidates if c.name == name), {})

    def start_for(self, name: str) -> dict[tuple[str, str], float] | None:
        """Where the refit of the model with effect ``name`` added starts
        (``diagnose(..., start=)``): this diagnosis's fit of it as a candidate, made here on
        its contact map when it was not ranked (no systematic residual, or not asked
        for); None without a contact map. A time constant then starts where the residual
        puts it: from its default, with no drift yet, it is not seen at all."""
        for c in self.candidates:
            if c.name == name:
                return c.start_values()
        cmap, noise = self.internals.get("contact_map"), self.internals.get("noise")
        if cmap is None or noise is None or "free" not in self.internals:
            return None
        cls = self.model.effect_class(name)
        Xf, lo_f, hi_f = self.internals["free"]
        rng = np.random.default_rng(0)  # the blind starts, as in the ranking
        _, fit = fit_candidate(cls, cmap, self.residual, Xf, lo_f, hi_f, noise, rng)
        theta = fit.coef_[: len(cls.params)]
        return {(name, p.name): float(theta[i]) for i, p in enumerate(cls.params)}

    def summary(self) -> dict:
        """JSON-ready figures (no per-point arrays)."""
        return {
            "model": self.model.name,
            "model_effects": list(self.model.effects),
            "points": int(self.residual.size),
            "valid_points": int(max(self.valid_points, self.residual.size)),
            "rms_mm": self.rms,
            "max_abs_mm": self.max_abs,
            "fit_percent": self.fit_percent,
            "moran_z": self.moran_z,
            "z_critical": self.z_critical,
            "offset_z": self.offset_z,
            "floor_mm": self.floor,
            "rms_in_frame_mm": self.rms_in_frame,
            "noise": self.noise,
            "systematic": self.systematic,
            "proposed": self.proposed,
            "explained": self.explained,
            "verdict": self.verdict,
            "fitted": {k: list(v) for k, v in self.fitted.items()},
            "regions": [{**r, "u": list(r["u"]), "v": list(r["v"])} for r in self.regions],
            "candidates": [
                {**c.as_dict(), "params": {k: list(v) for k, v in c.params.items()}}
                for c in self.candidates
            ],
            "confusable": [{**c, "pair": list(c["pair"])} for c in self.confusable],
            "probability_model": self.probability_model,
            "bic": self.bic,
            "rejected": list(self.rejected),
            "rejection_regions": [
                {**r, "u": list(r["u"]), "v": list(r["v"]), "errors_mm": list(r["errors_mm"])}
                for r in self.rejection_regions
            ],
            "runs": list(self.runs),
            "timings_s": self.timings,
        }


@dataclass(frozen=True, eq=False)
class ModelFit:
    """The model's prediction with its "fit" parameters refined: the effects and their
    prediction at the last iterate, the free parameters [(effect index, param index,
    name)], the contact map there, the free columns Xf (n, q) and their increments' bounds
    lo_f, hi_f (q,), the linear fit ``base`` of the increments to the full residual, and
    ``refine``: the re-simulations the checks of candidates may take (0 once a step was
    rolled back). With several runs: ``cmap`` stacks the runs' maps, ``Xf`` their rows.
    """

    effects: list
    prediction: Prediction
    free: list
    cmap: ContactMap
    Xf: np.ndarray
    lo_f: np.ndarray
    hi_f: np.ndarray
    base: BoundedGLS
    refine: int
    predictions: tuple = ()  # per run (``prediction`` is the first's)
    cmaps: tuple = ()  # per run (``cmap`` is the first's, or the stacked map of them all)


@dataclass(frozen=True, eq=False)
class Comparison:
    """The model's residual (n,) mm and prediction against the measurement, the residual's
    Moran Z and datum-frame offset z, whether it is systematic, its sum of squares (mm^2)
    and BIC, the model's fitted "fit" parameters and the spatial test
    (:func:`spatial_test`) the candidates are tested with."""

    residual: np.ndarray
    predicted: np.ndarray
    moran_z: float
    offset_z: float
    systematic: bool
    rss: float
    bic: float
    fitted: dict
    spatial: object = None  # (resid, X) -> Moran Z: the spatial test (spatial_test)


class _Laps:
    """Wall-clock seconds of each step (``timings``)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, key: str) -> None:
        now = time.perf_counter()
        self.times[key] = now - self._last
        self._last = now


def _free_params(model, effects):
    """[(effect index, param index, name)] of the model's "fit" parameters."""
    out = []
    for i, (entry, eff) in enumerate(zip(model.entries, effects, strict=True)):
        free = set(entry.free)
        out += [
            (i, k, f"{entry.type}.{p.name}") for k, p in enumerate(eff.params) if p.name in free
        ]
    return out


def _free_columns(cmap, effects, free):
    """(n, q) the contact map's columns of the free parameters ``free``."""
    cols = []
    for i, k, _ in free:
        cols.append(cmap.columns(effects[i], effects[i].theta)[:, k])
    return np.column_stack(cols) if cols else np.zeros((_rows(cmap), 0))


def _rows(cmap) -> int:
    """The rows of a contact map, an arm run's or a stack of them."""
    if hasattr(cmap, "maps"):
        return sum(_rows(m) for m in cmap.maps)
    return cmap.size if hasattr(cmap, "size") else cmap.index.size


def _free_bounds(effects, free):
    """(lo, hi) (q,) bounds of the free parameters' increments from their current values."""
    lo = np.array([effects[i].params[k].bounds[0] - effects[i].theta[k] for i, k, _ in free])
    hi = np.array([effects[i].params[k].bounds[1] - effects[i].theta[k] for i, k, _ in free])
    return lo.reshape(-1), hi.reshape(-1)


def fit_model(part, setups, model, dexels, cache, obs, noise, refine, say, start=None) -> ModelFit:
    """The model's prediction over the runs ``setups`` (:class:`RunSetup`; ``obs`` their
    stacked observation, ``noise`` its noise model), its "fit" parameters, shared by every
    run, refined by up to ``refine`` full re-simulations of every run: Gauss-Newton through
    the contact maps from ``start`` ({(effect, param): value}; the rest from the effects'
    defaults); a step that makes the full simulation fit worse is halved, at most three
    times, and the best iterate is kept. Predictions and generating samples are kept in
    ``cache``."""
    y = obs.y
    current = model.with_values(start) if start else model
    best, halvings, it = None, 0, 0
    while True:
        say(f"predict the model ({it + 1})")
        preds, run_effects = [], []
        for su in setups:
            effects = build_effects(current, part, su.cell)
            if su.arm:
                # Keyed by the run's measurement, kept with it (an id is reused once freed).
                key = (*su.hint_extra, current.to_toml())
                kept = cache.get(key)
                if kept is None or kept[0] is not su.obs.m:
                    kept = cache[key] = (su.obs.m, arm_predict(su.cell, su.obs.m, effects))
                pred = kept[1]
                preds.append(pred)
                run_effects.append(effects)
                continue
            key = (id(su.program), tuple(dexels), current.to_toml(), su.history)
            pred = cache.get(key)
            if pred is None:
                pred = cache[key] = predict(part, su.program, effects, dexels, su.history)
            preds.append(pred)
            run_effects.append(effects)
        effects = run_effects[0]
        free = _free_params(model, effects)
        predicted = np.concatenate(
            [p.error_at(su.obs.uv) for p, su in zip(preds, setups, strict=True)]
        )
        r_full = y - predicted
        rw = noise.whiten(r_full)
        rss_full = float(rw @ rw)
        vals = {
            (model.entries[i].type, effects[i].params[k].name): float(effects[i].theta[k])
            for i, k, _ in free
        }
        if best is not None and rss_full > best[0] and halvings < 3:
            halvings += 1
            current = model.with_values({k: 0.5 * (best[1][k] + v) for k, v in vals.items()})
            continue
        cmaps = []
        for su, pred, eff_e in zip(setups, preds, run_effects, strict=True):
            if su.arm:
                cmaps.append(arm_map(su.cell, su.obs.m, pred))
                continue
            hkey = run_hint_key(su)
            cm = contact_map(part, pred, su.obs.x_s, su.obs.n_s, eff_e, hint=cache.get(hkey))
            cache[hkey] = cm.samples[cm.index]
            cmaps.append(cm)
        cmap = cmaps[0] if len(cmaps) == 1 else StackedContactMap(tuple(cmaps))
        Xf = np.vstack(
            [_free_columns(cm, e, free) for cm, e in zip(cmaps, run_effects, strict=True)]
        )
        lo_f, hi_f = _free_bounds(effects, free)
        # The weak prior: the uniform distribution over the bounds, by its mean and
        # variance; increments, so its mean is the bounds' middle.
        base = BoundedGLS(lo_f, hi_f, noise, prior_center=0.5 * (lo_f + hi_f))
        base.fit(Xf, r_full)
        if best is not None and rss_full > best[0]:
            # Halving did not help: go back to the best iterate and stop there.
            current = model.with_values(best[1])
            refine, it = 0, refine
            best = None
            continue
        best = (rss_full, vals)
        if not free:
            break
        step = {}
        for (i, k, _), b in zip(free, base.coef_, strict=True):
            step[(model.entries[i].type, effects[i].params[k].name)] = float(
                effects[i].theta[k] + b
            )
        change = np.abs(base.coef_) / np.maximum(np.abs(hi_f - lo_f), 1e-300)
        if it >= refine or change.max() < 1e-4:
            break
        it, halvings = it + 1, 0
        current = model.with_values(step)
    return ModelFit(
        effects, preds[0], free, cmap, Xf, lo_f, hi_f, base, refine, tuple(preds), tuple(cmaps)
    )


def profile_interval(fit: ModelFit, j: int, noise: NoiseModel, m: int = 1):
    """(value, lo95, hi95) of the model's free parameter j, a scale parameter, by its
    profile likelihood (:func:`compensation.diagnose.profile.scale_profile`): held over
    its bounds, the other free parameters refitted through the contact map."""
    i, k, _ = fit.free[j]
    eff, base = fit.effects[i], fit.base
    theta0 = np.asarray(eff.theta, float)
    same = [jj for jj, f in enumerate(fit.free) if f[0] == i and jj != j]
    rest = [jj for jj, f in enumerate(fit.free) if f[0] != i]
    n, q = base.residual_.size, fit.Xf.shape[1]
    return scale_profile(
        fit.cmap,
        eff,
        k,
        theta0,
        theta0,
        [fit.free[jj][1] for jj in same],
        base.residual_ + fit.Xf @ base.coef_,  # the residual the increments were fitted to
        (fit.lo_f[same], fit.hi_f[same]),
        (fit.Xf[:, rest], fit.lo_f[rest], fit.hi_f[rest]),
        noise,
        (base.rss_ / max(n - q, 1), n - q, m),
        float(theta0[k] + base.coef_[j]),
    )


def spatial_test(obs: Observation, noise, setups=None):
    """The spatial test of a residual, ``test(resid (n,), X (n, q))``: its Moran Z with the
    constant, the frame rows and X projected out; with several runs the weights are each
    cut's over its own points (block diagonal) and a constant per run is projected out with
    its frame. An arm run's rows are poses, not a surface: the test leaves them out (their
    own is the lack of fit, :meth:`ArmNoise.misfit_z`)."""
    if setups is None or len(setups) == 1:
        weights = inverse_distance_weights(obs.x_s)  # over the foot points (Measurement.feet)
        return lambda r, X: moran_z(r, weights, X, obs.frame_rows, noise)
    cuts = [k for k, su in enumerate(setups) if not su.arm]
    sls = run_slices(setups)
    rows = np.concatenate([np.arange(sls[k].start, sls[k].stop) for k in cuts])
    weights = block_weights([inverse_distance_weights(setups[k].obs.x_s) for k in cuts])
    ones = block_diag([np.ones((setups[k].obs.y.size, 1)) for k in cuts])
    frame = np.hstack([ones[:, 1:], obs.frame_rows[rows]])  # moran_z adds the first constant
    parts = [noise.parts[k] for k in cuts]
    cut_noise = parts[0] if len(parts) == 1 else StackedNoise(tuple(parts))
    return lambda r, X: moran_z(r[rows], weights, X[rows], frame, cut_noise)


def compare(obs: Observation, fit: ModelFit, noise: NoiseModel, setups=None) -> Comparison:
    """The residual of the refined model against the measurement and its tests: Moran Z
    (the constant, the frame rows and the free columns projected out) and the datum-frame
    offset z, systematic when either reaches ``Z_CRIT``; the fitted parameters with 95 %
    intervals simultaneous over each effect's free parameters. With several runs
    (``setups``) the spatial weights are each run's over its own points (block diagonal),
    a constant per run is projected out with its frame, and the frames' chi-squares add."""
    resid = fit.base.residual_
    n, q = resid.size, fit.Xf.shape[1]
    spatial = spatial_test(obs, noise, setups)
    z0 = spatial(resid, fit.Xf)
    arm_z = 0.0
    if setups is not None and len(setups) > 1:
        for su, sl, nz in zip(setups, run_slices(setups), noise.parts, strict=True):
            if su.arm:  # an arm run's own test: its lack of fit against the tracker's noise
                arm_z = max(arm_z, nz.misfit_z(resid[sl]))
    off0 = noise.frame_z(resid)
    fitted = {}
    for j, (i, k, nm) in enumerate(fit.free):
        p = fit.effects[i].params[k]
        val = fit.effects[i].theta[k] + fit.base.coef_[j]
        m_i = sum(1 for f in fit.free if f[0] == i)
        if is_scale(p):
            fitted[nm] = profile_interval(fit, j, noise, m_i)
        else:
            sd = math.sqrt(max(fit.base.cov_[j, j], 0))
            fitted[nm] = interval(val, sd, n - q, *p.bounds, m_i)
    return Comparison(
        spatial=spatial,
        residual=resid,
        predicted=obs.y - resid,
        moran_z=z0,
        offset_z=off0,
        systematic=bool(z0 >= Z_CRIT or off0 >= Z_CRIT or arm_z >= Z_CRIT),
        rss=float(resid @ resid),
        bic=bic(fit.base.rss_, n, q),
        fitted=fitted,
    )


def diagnose(
    part,
    cell,
    points,
    model: Model,
    *,
    candidates=None,
    progress=None,
    program=None,
    dexels: tuple[int, int] = (200, 30),
    refine: int = 2,
    measurement=None,
    cache: dict | None = None,
    check_top: bool = True,
    start: dict | None = None,
    rank_all: bool = False,
) -> Diagnosis:
    """Compare ``model`` with the measured ``points`` (a PointSet) of ``part`` cut in
    ``cell`` and rank the candidate effects the model lacks (default: every repeatable
    effect it can name). ``points`` may also be a sequence of :class:`RunPoints`, the runs
    of one measurement (each with its cell, program and history): then every fit is joint
    over all runs, the effects' parameters shared, each run with its own datum frame and
    noise model. ``program``: the program that cut the part (default: the nominal one);
    ``dexels``: the cut simulation's grid; ``refine``: full re-simulations at the
    fitted values of the model's "fit" parameters; ``measurement``: a ready
    :class:`metrology.report.Measurement` of the points; ``cache``: predictions, the datum
    frame's covariance and generating samples kept between calls on the same inputs;
    ``check_top``: refit the best candidates through the full simulation; ``start``:
    {(effect, param): value} where the refit of the model's "fit" parameters starts
    (default: the effects' defaults; :meth:`Diagnosis.start_for` gives an added effect's);
    ``rank_all``: rank the candidates even with no systematic residual (what could hide
    below the floor; the verdict is the same). ``progress`` takes messages."""
    say = progress or (lambda _msg: None)
    laps = _Laps()
    say("align and decompose the measurement")
    cache = {} if cache is None else cache  # shared with the full-simulation checks
    setups = setups_of(part, cell, points, program, measurement, cache)
    obs = stack_observations([su.obs for su in setups])
    laps.lap("measure")  # the runs' programs are made with their set-ups, in this lap
    parts = []
    for su in setups:
        if su.arm:  # after the cuts, whose datum faces say the tracker's noise
            tracker = su.obs.m.stated_sigma()
            if tracker is None:
                tracker = tracker_sigma(setups[0].obs.m) or parts[0].sigma
            parts.append(arm_noise(su.obs, arm_sigma(tracker, model.path_noise)))
            continue
        sigma_w, P = point_noise(
            part,
            su.cell,
            model,
            su.program,
            dexels,
            cache,
            su.obs.m,
            su.obs.x_s,
            su.obs.n_s,
            su.history,
        )
        parts.append(noise_covariance(sigma_w, su.obs.frame_rows, su.obs.frame_cov, P))
    noise = parts[0] if len(parts) == 1 else StackedNoise(tuple(parts))
    fit = fit_model(part, setups, model, dexels, cache, obs, noise, refine, say, start)
    laps.lap("predict")
    cmp = compare(obs, fit, noise, setups)
    laps.lap("compare")

    first, cm0 = setups[0], fit.cmaps[0]
    orient = orientation(part, first.program.tcp_path(), first.obs.uv, cm0.samples[cm0.index])
    rejected, rejection_regions = [], []
    for su in setups:
        tag = {} if len(setups) == 1 else {"run": su.label}
        if su.arm:  # gross outliers of the tracker's points of the arm
            rejected += [{**r, **tag} for r in su.obs.m.rejected]
            continue
        rejected += [{**r, **tag} for r in rejected_points(su.obs.m)]
        rejection_regions += [
            {**r, **tag, "text": f"{su.label}: {r['text']}" if tag else r["text"]}
            for r in rejection_words(part, su.obs.m, orient)
        ]
    rejected, rejection_regions = tuple(rejected), tuple(rejection_regions)
    regions, grid = (), None
    if cmp.systematic:
        say("where it fails")
        # Where the first run fails (its own noise model): the other runs' regions are in
        # the per-run figures.
        sl = run_slices(setups)[0]
        regions, grid = failing_regions(
            part, first.obs.uv, first.obs.x_s, cmp.residual[sl], parts[0], orient, Z_CRIT
        )
    laps.lap("regions")

    names = candidate_names(model, candidates)
    ranked, sigs, fitted_sigs = [], {}, {}
    if cmp.systematic or rank_all:
        tests = (cmp.spatial, cmp.bic, cmp.rss)
        free = (fit.Xf, fit.lo_f, fit.hi_f)
        ctx = fit.prediction.execution.context  # the first run's: where variants are chosen
        ranked, sigs, fitted_sigs = rank_candidates(
            names, model, fit.cmap, cmp.residual, free, noise, tests, say, ctx
        )
    if ranked and check_top:
        # The contact map is first order about the model's execution; a large missing
        # effect moves the engagement and the forces: refit the best through the full
        # simulation.
        runs = [
            RunPoints(su.obs.m.points, su.cell, su.program, su.history, su.label, su.obs.m)
            for su in setups
        ]

        def rediagnose(with_candidate, start_at):
            return diagnose(
                part,
                cell,
                runs if len(runs) > 1 else runs[0].points,
                with_candidate,
                candidates=[],
                program=first.program,
                dexels=dexels,
                refine=fit.refine,
                measurement=first.obs.m,
                cache=cache,
                check_top=False,
                start=start_at,
            )

        ranked = check_best(ranked, rediagnose, model, noise, cmp.rss, say)
    p_model, p_cand = posterior([c.delta_bic for c in ranked])
    ranked = [replace(c, probability=float(p)) for c, p in zip(ranked, p_cand, strict=True)]
    laps.lap("candidates")
    n = cmp.residual.size
    confusable = confusable_pairs(ranked, sigs, fitted_sigs, fit.Xf, noise, n)
    confusable += probable_pairs(ranked, confusable)
    laps.lap("identifiability")
    conclusion = verdict(
        cmp.systematic, ranked, cmp.rss, noise, n, confusable, cmp.moran_z, cmp.offset_z
    )
    if rejection_regions:  # the fit never saw them: the verdict must not read as the whole story
        words, *rest = conclusion
        where = "; ".join(r["text"] for r in rejection_regions)
        conclusion = (f"{words}; but the measurement's rejections cluster: {where}", *rest)
    found = (regions, grid, tuple(ranked), tuple(confusable), conclusion)
    d = _assemble(model, obs, fit, cmp, noise, found, laps.times)
    return replace(
        d,
        rejected=rejected,
        rejection_regions=rejection_regions,
        probability_model=p_model if ranked else float("nan"),
        bic=cmp.bic,
        runs=run_figures(setups, cmp.residual, parts) if len(setups) > 1 else (),
    )


def _assemble(model, obs, fit, cmp, noise, found, timings) -> Diagnosis:
    """The :class:`Diagnosis` of the steps' results; ``found`` = (regions, field grid,
    ranked candidates, confusable pairs, (verdict, proposed, explained))."""
    regions, grid, ranked, confusable, (words, proposed, explained) = found
    resid, y = cmp.residual, obs.y
    spread = np.linalg.norm(y - y.mean())
    return Diagnosis(
        model=model,
        uv=obs.uv,
        xyz=obs.xyz,
        measured=y,
        predicted=cmp.predicted,
        residual=resid,
        rms=float(np.sqrt(np.mean(resid**2))),
        max_abs=float(np.abs(resid).max()),
        fit_percent=float(100 * (1 - np.linalg.norm(resid) / spread)) if spread > 0 else 0.0,
        moran_z=cmp.moran_z,
        z_critical=Z_CRIT,
        regions=regions,
        candidates=ranked,
        verdict=words,
        offset_z=cmp.offset_z,
        confusable=confusable,
        floor=noise.floor,
        rms_in_frame=noise.rms_in_frame(resid),
        noise={
            "random_sigma_mm": noise.point_sigma,
            "white_sigma_mm": noise.sigma,
            "path_sigma_mm": noise.sigma_path,
            "datum_sigma_mm": noise.sigma_d,
            "floor": NOISE_FLOOR_NOTE,
        },
        systematic=cmp.systematic,
        proposed=proposed,
        explained=explained,
        fitted=cmp.fitted,
        field_grid=grid,
        timings={k: round(v, 3) for k, v in timings.items()},
        valid_points=obs.n_valid,
        internals={
            "contact_map": fit.cmap,
            "noise": noise,
            "prediction": fit.prediction,
            "effects": fit.effects,
            "free": (fit.Xf, fit.lo_f, fit.hi_f),
        },
    )
