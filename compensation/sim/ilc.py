"""Offline ILC of a robot program on robomill's dynamic robot model, end to end.

Each method runs the papers' pipeline on the simulated cell (:mod:`robotprog.dynamics`) in a
world (:mod:`compensation.sim.world`):

1. identification experiments on the dynamic model around configurations of the path
   (:mod:`compensation.sim.ilc_ident`), giving the models the laws need;
2. iterations (:func:`robotprog.ilc.run_ilc`): the program runs on the dynamic model with
   the world's effects (every run draws new noise streams), is measured
   (:func:`compensation.sim.ilc_plant.measure`), and the reference is corrected by the
   law; divergence stops the run with the best program kept;
3. the corrected :class:`~robotprog.program.RobotProgram` (a joint correction) and its files.

The ILC sees only identified models and measurements, never the execution model.

Coordinates. armside, force and norm-optimal work per Cartesian axis on the tool tip's
position in the part frame (x, y, z, mm); the correction u (N, 3) mm is a translation of
the tool tip, applied to the joints by the inverse tool Jacobian of the nominal program.
els works in joint space (rad): the 6-D tracker error (translation mm, rotation rad, part
frame) is mapped to joints by the inverse Jacobian
(:func:`robotprog.ilc.cartesian_to_joint`). The laws and their papers: docs/methods/ilc.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cam import atomic
from cam.part import Part
from compensation.sim.ilc_ident import (
    identify_armside,
    identify_compliance,
    identify_impulse_responses,
    identify_local_arx,
)
from compensation.sim.ilc_plant import (
    ILCSetup,
    Measured,
    cartesian_correction,
    ilc_setup,
    measure,
    tool_jacobians,
)
from compensation.sim.world import World
from robotprog import ilc as ilclaw
from robotprog.program import RobotProgram

__all__ = ["METHODS", "ILCRun", "corrected_program", "run_method", "write_ilc"]

METHODS = ("armside", "force", "norm-optimal", "els")


@dataclass(frozen=True, eq=False)
class ILCRun:
    """An ILC run of one method.

    method; result : :class:`robotprog.ilc.ILCResult` (the measured error per iteration
    and the stop reason); true_rms, true_max : (iterations run,) RMS and max over the
    samples of the true tool-tip error |r - tip| (simulation only: no measurement
    noise), mm; program : the corrected program of
    the best iteration; nominal : the program it started from; models : what was
    identified (JSON-ready, for the report); identified : the identified models
    themselves (pass them to :func:`run_method` to skip identification on the same
    program and setup); t : (N,) s; errors_true : per run (N, 3) mm."""

    method: str
    result: ilclaw.ILCResult
    program: RobotProgram
    nominal: RobotProgram
    errors_true: tuple[np.ndarray, ...]
    models: dict = field(default_factory=dict)
    identified: dict = field(default_factory=dict, repr=False)

    @property
    def t(self) -> np.ndarray:
        return self.nominal.t

    @property
    def true_rms(self) -> np.ndarray:
        """(iterations run,) RMS over samples of |true error| (Euclidean), mm."""
        return np.array([np.sqrt(np.mean(np.sum(e**2, axis=1))) for e in self.errors_true])

    @property
    def true_max(self) -> np.ndarray:
        return np.array([np.linalg.norm(e, axis=1).max() for e in self.errors_true])

    def table(self) -> list[dict]:
        """One row per iteration: measured RMS / max overall and per axis, and the truth."""
        axes = (
            ("x", "y", "z")
            if self.method != "els"
            else tuple(f"j{i + 1}" for i in range(self.nominal.q.shape[1]))
        )
        unit = "mm" if self.method != "els" else "rad"
        rows = []
        for h, e in zip(self.result.history, self.errors_true, strict=True):
            row = {"iteration": h.iteration, f"rms_{unit}": h.rms, f"max_{unit}": h.max}
            row.update({f"rms_{a}_{unit}": float(v) for a, v in zip(axes, h.rms_axis, strict=True)})
            row.update({f"max_{a}_{unit}": float(v) for a, v in zip(axes, h.max_axis, strict=True)})
            d = np.linalg.norm(e, axis=1)
            row["true_rms_mm"] = float(np.sqrt(np.mean(d**2)))
            row["true_max_mm"] = float(d.max())
            row.update(
                {
                    f"true_rms_{a}_mm": float(v)
                    for a, v in zip("xyz", np.sqrt(np.mean(e**2, axis=0)), strict=True)
                }
            )
            rows.append(row)
        return rows


@dataclass(frozen=True, eq=False)
class _Runs:
    """The runs of one ILC: the setup, the nominal program's tool Jacobians J (N, 6, n),
    the measured runs so far, the models identified (``known``, reused across runs) and
    what the report says about them (``models``, JSON-ready)."""

    setup: ILCSetup
    J: np.ndarray
    say: Callable[[str], None]
    known: dict
    runs: list = field(default_factory=list)
    models: dict = field(default_factory=dict)

    @property
    def program(self) -> RobotProgram:
        return self.setup.program

    def once(self, key: str, identify):
        # Identification is the expensive part; an earlier run's models are reused.
        if key not in self.known:
            self.say(f"identification: {key}")
            self.known[key] = identify(self.setup)
        return self.known[key]

    def measured(self, dq: np.ndarray) -> Measured:
        """Run the nominal program corrected by dq (N, n) rad and measure it."""
        k = len(self.runs)
        self.say(f"run {k}")
        m = measure(self.setup, self.program.with_joint_correction(dq), k)
        self.runs.append(m)
        return m

    def at_tip(self, u: np.ndarray) -> Measured:
        """Run the program with the tool tip moved by u (N, 3) mm, part frame."""
        return self.measured(cartesian_correction(self.program, u, self.J))


def _els(runs: _Runs, iterations: int, h: float, growth_tol: float):
    """The ELS ILC in joint space: (result, best joint correction (N, n) rad)."""
    g = runs.once("impulse responses", identify_impulse_responses)
    runs.models["impulse_response_taps"] = g.shape[1]
    runs.models["impulse_response_dc_gain"] = g.sum(axis=1).tolist()
    q_nom = runs.program.q

    def plant_els(u):
        m = runs.measured(u)
        e_x = np.hstack([m.r - m.y_arm, m.rot_err])
        return q_nom - ilclaw.cartesian_to_joint(runs.J, e_x)

    res = ilclaw.run_ilc(
        plant_els,
        lambda u, e: ilclaw.els_update(u, e, g, h),
        np.zeros_like(q_nom),
        q_nom,
        iterations,
        growth_tol=growth_tol,
    )
    return res, res.u


def _norm_optimal(runs: _Runs, Q, weight: float):
    """(plant, update) of the norm-optimal ILC on N_m = 3 local ARX models per axis."""
    local, weights, fits = runs.once("local ARX models", identify_local_arx)
    runs.models["local_arx_fit_pct"] = fits.tolist()
    blocks = [ilclaw.interpolate_arx(local[i], weights) for i in range(3)]
    no = ilclaw.norm_optimal(blocks, V=1.0, W=weight)
    # The monotone-convergence quantity on the identified model (the true plant is not
    # known to the ILC): sigma_max(Q (I - L G^)), by Lanczos through the solves.
    chk = ilclaw.convergence_factor(no, Q, method="lanczos")
    runs.models["convergence_factor"] = {
        "sigma_max": chk.sigma,
        "monotone": bool(chk.monotone),
        "method": chk.method,
        "message": chk.message,
    }

    def plant(u):
        return runs.at_tip(u).y_arm

    def update(u, e):
        return no.update(u, e, Q)

    return plant, update


def _arm_side(runs: _Runs, method: str, Q, r: np.ndarray):
    """(plant, update) of the armside ILC (tracker, with G_M from the first two runs) or
    the force ILC (resolvers and force sensor only) on G_R and G_K."""
    gr, fits = runs.once("G_R", identify_armside)
    inverses = [ilclaw.stable_inverse(m.b, m.a) for m in gr]
    g_k, static = runs.once("G_K", identify_compliance)
    runs.models["g_r_fit_pct"] = fits.tolist()
    runs.models["g_k_static_mm_per_n"] = static.tolist()
    if method == "force":

        def plant(u):
            m = runs.at_tip(u)
            return r - ilclaw.force_measurement_error(m.r, m.y_res, m.force, g_k)

        def update(u, e):
            return ilclaw.arm_side_update(u, e, inverses, Q)

        return plant, update
    g_m: dict = {}

    def plant(u):
        return runs.at_tip(u).y_arm

    def update(u, e):
        if len(runs.runs) >= 2 and not g_m:
            g_m.update(_process_stiffness(runs.runs[0], runs.runs[1], runs.models))
        gm = g_m or None
        return ilclaw.arm_side_update(u, e, inverses, Q, g_k if gm else None, gm)

    return plant, update


def _cartesian(runs: _Runs, method, iterations, q_cutoff_hz, weight, growth_tol):
    """An ILC on the tool tip's position (armside, force, norm-optimal): (result, best
    joint correction (N, n) rad)."""
    prog = runs.program
    fc = q_cutoff_hz if q_cutoff_hz is not None else (40.0 if method == "norm-optimal" else 15.0)
    Q = ilclaw.ZeroPhaseLowpass(fc, prog.cell.cycle)
    runs.models["q_cutoff_hz"] = fc
    r = prog.tcp_path()[:, :3, 3]
    if method == "norm-optimal":
        plant, update = _norm_optimal(runs, Q, weight)
    else:
        plant, update = _arm_side(runs, method, Q, r)
    floor = 0.0 if method == "force" else 1.05 * runs.setup.sigma  # tracker noise alone
    res = ilclaw.run_ilc(
        plant, update, np.zeros_like(r), r, iterations, growth_tol=growth_tol, atol=floor
    )
    return res, cartesian_correction(prog, res.u, runs.J)


def run_method(
    setup: ILCSetup,
    method: str,
    iterations: int = 3,
    *,
    q_cutoff_hz: float | None = None,
    h: float = 1000.0,
    weight: float = 0.5,
    growth_tol: float = 0.2,
    identified: dict | None = None,
    progress=None,
) -> ILCRun:
    """Identify the models of ``method`` on the dynamic model and iterate.

    method : "armside" (G_R per axis from chirps, L~ its stable inverse, G_K from force
    multisines and G_M the process stiffness estimated from the runs: u+ = Q(u + L~ (I -
    G_K G_M) e)); "force" (the same update on e = r - y_r - G_K f: resolvers and force
    sensor only); "norm-optimal" (N_m = 3 local ARX per axis from multisines, hat-
    interpolated along the path; u+ = Q(u + L e), V = I, W = ``weight`` I); "els" (FIR
    per joint, the ELS step with regularisation ``h``, joint errors from the 6-D tracker
    error by the inverse Jacobian). The run stops as DIVERGED when the measured RMS error
    grows ``growth_tol`` above the best so far (the best program is kept), as CONVERGED
    when a tracker-measured error is down to the tracker's noise. q_cutoff_hz : the
    zero-phase Q filter's cut-off (default 15 Hz for armside / force, 40 Hz for
    norm-optimal; els uses no Q). ``identified`` : the models of an earlier run of the
    same setup (:attr:`ILCRun.identified`), reused instead of identifying again.
    ``progress`` (callable taking a message) reports the stages."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    prog = setup.program
    dt = prog.cell.cycle
    if len(prog) > 2 and not np.allclose(np.diff(prog.t), dt, rtol=1e-6, atol=1e-9):
        raise ValueError("the program is not sampled at its cell's controller cycle")
    J = tool_jacobians(prog.cell, prog.q)
    runs = _Runs(setup, J, progress or (lambda _m: None), dict(identified or {}))
    if method == "els":
        res, best_dq = _els(runs, iterations, h, growth_tol)
    else:
        res, best_dq = _cartesian(runs, method, iterations, q_cutoff_hz, weight, growth_tol)
    return ILCRun(
        method,
        res,
        prog.with_joint_correction(best_dq),
        prog,
        tuple(m.e_true for m in runs.runs[: len(res.history)]),
        runs.models,
        runs.known,
    )


def _process_stiffness(m0: Measured, m1: Measured, models: dict) -> dict:
    """G_M as a static 3 x 3 process stiffness (N/mm), force change over position change
    between the first two runs (both measured: tracker and force sensor), ridge-
    regularised so that a correction along one direction only leaves the others at 0."""
    dy = m1.y_arm - m0.y_arm
    df = m1.force - m0.force
    A = dy.T @ dy
    lam = 1e-2 * np.trace(A) / 3 + 1e-12
    K = np.linalg.solve(A + lam * np.eye(3), dy.T @ df).T  # df = K dy
    models["g_m_static_n_per_mm"] = K.tolist()
    return {(i, j): (np.array([K[i, j]]), np.array([1.0])) for i in range(3) for j in range(3)}


def corrected_program(
    part: Part,
    program: RobotProgram,
    world: World,
    method: str = "armside",
    iterations: int = 3,
    **options,
) -> RobotProgram:
    """The ILC-corrected program of ``program`` cut in ``world`` (the best iteration's);
    what :func:`compensation.sim.loop.closed_loop` can cut instead of the nominal
    program."""
    return run_method(ilc_setup(program, part, world), method, iterations, **options).program


def _png(run: ILCRun) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam.errormap import png_bytes

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    for k, e in enumerate(run.errors_true):
        ax1.plot(run.t, np.linalg.norm(e, axis=1) * 1000, lw=0.8, label=f"iteration {k}")
    ax1.set_xlabel("t (s)")
    ax1.set_ylabel("|tool tip error| (um, truth)")
    ax1.set_title(f"{run.method} ILC: error along the path")
    ax1.legend(fontsize=8)
    k = np.arange(len(run.errors_true))
    ax2.semilogy(k, run.true_rms * 1000, "o-", label="RMS (truth), um")
    ax2.semilogy(k, run.true_max * 1000, "s-", label="max (truth), um")
    if run.method != "els":
        ax2.semilogy(k, run.result.rms * 1000, "x--", label="RMS per axis (measured), um")
    ax2.set_xlabel("iteration")
    ax2.set_xticks(k)
    ax2.legend(fontsize=8)
    ax2.set_title("convergence")
    fig.tight_layout()
    return png_bytes(fig)


def write_ilc(run: ILCRun, out_dir, name: str = "program") -> list[Path]:
    """ilc.json (summary, models, stop reason), ilc.csv (per iteration RMS / max overall
    and per axis, measured and true), ilc.png, and the corrected program as joints.csv,
    KRL and RAPID; every file atomically."""
    from robotprog.export import write_program_files

    out = Path(out_dir)
    rows = run.table()
    keys = list(rows[0])
    csv = "\n".join([",".join(keys)] + [",".join(f"{r[k]:.9g}" for k in keys) for r in rows])
    summary = {
        "method": run.method,
        "status": str(run.result.status),
        "message": run.result.message,
        "best_iteration": run.result.best,
        "iterations": rows,
        "models": run.models,
        "samples": len(run.nominal),
        "cycle_s": run.nominal.cycle,
    }
    files = [
        atomic.write_text(out / "ilc.json", json.dumps(summary, indent=2) + "\n"),
        atomic.write_text(out / "ilc.csv", csv + "\n"),
        atomic.write_bytes(out / "ilc.png", _png(run)),
    ]
    return files + write_program_files(out, run.program, name)
