"""Model versus measurement: where the user's model fails and which physical effect is
missing (``robomill diagnose``).

:func:`diagnose` compares a :class:`~compensation.model.Model` with the measured points of
a part (units mm, s, rad, N; part frame; errors + = material left) and returns a
:class:`Diagnosis`: the residual and its tests against the noise floor, where it fails,
the candidate effects ranked by BIC with simultaneous intervals, the pairs the measurement
cannot tell apart and a verdict. :func:`add_and_refit` adds effects in turn;
:func:`write_diagnosis` writes the text, JSON, CSV and PNG outputs. The method and the
experiments behind it are in ``docs/methods/diagnosis.md``.

Modules, one a step: :mod:`.contact` (the model's prediction and the linear contact map),
:mod:`.noise` (the noise model and the tests that use it), :mod:`.candidates` (fitting and
ranking the candidates), :mod:`.evidence` (BIC, intervals, confusable pairs, the verdict),
:mod:`.words` (where it fails, in words), :mod:`.runs` (the runs of a measurement and
their observations), :mod:`.core` (:func:`diagnose`), :mod:`.refit`, :mod:`.suggest`
(the next experiment) and :mod:`.report`.
"""

from compensation.diagnose.candidates import (
    CHECK_BIC,
    CHECK_TOP,
    GN_MAX_NFEV,
    Candidate,
    candidate_names,
    check_best,
    checked,
    fit_candidate,
    rank_candidates,
)
from compensation.diagnose.contact import (
    HINT_WINDOW,
    ContactMap,
    Prediction,
    contact_map,
    generating_samples,
    hint_key,
    predict,
)
from compensation.diagnose.core import (
    Comparison,
    Diagnosis,
    ModelFit,
    compare,
    diagnose,
    fit_model,
    profile_interval,
)
from compensation.diagnose.evidence import (
    CONFUSABLE,
    EVIDENCE_BIC,
    EVIDENCE_TEMPERATURE,
    Z_CRIT,
    bic,
    confusable_pairs,
    correlated_pairs,
    evidence_pairs,
    interval,
    leaves_no_pattern,
    posterior,
    reproduce,
    verdict,
)
from compensation.diagnose.noise import (
    NoiseModel,
    StackedNoise,
    datum_frame_covariance,
    low_rank,
    moran_z,
    noise_covariance,
    path_factor,
    point_noise,
    time_factor,
    tracker_sigma,
    wander_noise,
    white_sigma,
)
from compensation.diagnose.outliers import clustered_rejections, rejected_points
from compensation.diagnose.profile import PROFILE_POINTS, is_scale, scale_profile
from compensation.diagnose.refit import (
    SELECT_EVIDENCE,
    SELECT_STEPS,
    Refit,
    add_and_refit,
    proposal,
    select_effects,
)
from compensation.diagnose.report import (
    diagnosis_text,
    maps_png,
    ranking_png,
    refit_png,
    write_diagnosis,
)
from compensation.diagnose.runs import (
    DIAGNOSE_POINTS,
    Observation,
    RunPoints,
    observe,
    prepared_runs,
    stack_observations,
)
from compensation.diagnose.words import (
    Orientation,
    explain,
    failing_regions,
    first_sentence,
    fmt,
    orientation,
    rejection_words,
    suggestion,
)
from compensation.model import Model, load_model

__all__ = [
    "CHECK_BIC",
    "CHECK_TOP",
    "CONFUSABLE",
    "DIAGNOSE_POINTS",
    "EVIDENCE_BIC",
    "EVIDENCE_TEMPERATURE",
    "GN_MAX_NFEV",
    "HINT_WINDOW",
    "PROFILE_POINTS",
    "SELECT_EVIDENCE",
    "SELECT_STEPS",
    "Z_CRIT",
    "Candidate",
    "Comparison",
    "ContactMap",
    "Diagnosis",
    "Model",
    "ModelFit",
    "NoiseModel",
    "Observation",
    "Orientation",
    "Prediction",
    "Refit",
    "RunPoints",
    "StackedNoise",
    "add_and_refit",
    "bic",
    "candidate_names",
    "check_best",
    "checked",
    "clustered_rejections",
    "compare",
    "confusable_pairs",
    "contact_map",
    "correlated_pairs",
    "datum_frame_covariance",
    "diagnose",
    "diagnosis_text",
    "evidence_pairs",
    "explain",
    "failing_regions",
    "first_sentence",
    "fit_candidate",
    "fit_model",
    "fmt",
    "generating_samples",
    "hint_key",
    "interval",
    "is_scale",
    "leaves_no_pattern",
    "load_model",
    "low_rank",
    "maps_png",
    "moran_z",
    "noise_covariance",
    "observe",
    "orientation",
    "path_factor",
    "point_noise",
    "posterior",
    "predict",
    "prepared_runs",
    "profile_interval",
    "proposal",
    "rank_candidates",
    "ranking_png",
    "refit_png",
    "rejected_points",
    "rejection_words",
    "reproduce",
    "scale_profile",
    "select_effects",
    "stack_observations",
    "suggestion",
    "time_factor",
    "tracker_sigma",
    "verdict",
    "wander_noise",
    "white_sigma",
    "write_diagnosis",
]
