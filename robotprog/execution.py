"""Quasi-static execution: a robot program, the cutting process and physical effects give
the actual tool poses, cutter radius and cutting wrench along the path.

Effects come in as objects with a ``stage`` ("cutting_force", "tool_pose",
"tool_geometry") and ``apply(ctx)`` returning their deviation (the shape is set out in
:mod:`compensation.effects.base`); this module does not import them, so robotprog stays
below compensation. The coupling between deflection and the actual radial depth of cut is
solved by fixed-point iteration. A dynamic execution model can replace this one behind the
same :func:`execute`. Units: mm, s, N, rad; part frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cam import se3
from cam.cl import CUT
from cam.memo import memoized

__all__ = [
    "Engagement",
    "Execution",
    "ExecutionContext",
    "History",
    "compose_poses",
    "execute",
    "nominal_engagement",
    "program_cut_length",
    "still_context",
    "stock_along",
    "thermal_state",
]


@dataclass(frozen=True)
class History:
    """What the cell did before a run, as far as effects with a memory care: ``running``,
    the earlier intervals (start, end) s in which the spindle ran and the arm cut, in this
    run's time (so both negative or zero, in order); ``heating``, whether this run heats
    (a cut: True; tracker measurements of the still arm: False); ``cut_length`` mm, the
    length the same cutter cut before (its wear). The default: a cold cell, a new tool."""

    running: tuple[tuple[float, float], ...] = ()
    heating: bool = True
    cut_length: float = 0.0

    def __post_init__(self) -> None:
        last = -np.inf
        for start, end in self.running:
            if not (last <= start <= end <= 0.0):
                raise ValueError(
                    f"History.running needs ordered intervals at or before t = 0, got "
                    f"{self.running}"
                )
            last = end
        if not (np.isfinite(self.cut_length) and self.cut_length >= 0):
            raise ValueError(f"History.cut_length must be >= 0 mm, got {self.cut_length}")


def thermal_state(
    t: np.ndarray, tau: float, history: History | None
) -> tuple[np.ndarray, np.ndarray]:
    """The warm-up state x(t) in [0, 1] and its derivative dx/dtau (1/s), both (N,), at
    this run's times t (N,) s of a first-order thermal system of time constant tau s:
    dx/dt = (u - x) / tau with u = 1 while the spindle runs and 0 otherwise, from cold
    (x = 0) before the history's first interval. A single run from cold gives
    1 - exp(-t / tau); heat built up in earlier runs decays in the pauses between them."""
    t = np.asarray(t, float)
    h = History() if history is None else history
    x0 = dx0 = 0.0
    for start, end in h.running:  # each earlier interval's heat, decayed to t = 0
        x0 += math.exp(end / tau) - math.exp(start / tau)
        dx0 += (start * math.exp(start / tau) - end * math.exp(end / tau)) / tau**2
    decay = np.exp(-t / tau)
    ddecay = decay * t / tau**2
    if h.heating:
        return 1.0 - (1.0 - x0) * decay, dx0 * decay - (1.0 - x0) * ddecay
    return x0 * decay, dx0 * decay + x0 * ddecay


@dataclass(frozen=True, eq=False)
class ExecutionContext:
    """What effects see of an execution, in the part frame (mm, s, rad, N).

    t : (N,) s; q : (N, n) joint angles, rad; T_part_tool : (N, 4, 4) nominal tool poses;
    cut_length : (N,) mm of engaged cutting so far by this cutter (earlier runs included);
    wrench : (N, 6) force (N) and moment (N mm) on the tool at its tip, part frame, or
    None before forces are known; robot and cell give the kinematics; tool is the part
    file's cutter; history : what the cell did before this run (:class:`History`).
    """

    t: np.ndarray
    q: np.ndarray
    T_part_tool: np.ndarray
    cut_length: np.ndarray
    cell: object
    tool: object
    wrench: np.ndarray | None = None
    engagement: Engagement | None = None
    history: History | None = None

    @property
    def n(self) -> int:
        return self.t.size


@dataclass(frozen=True, eq=False)
class Engagement:
    """How the cutter meets the material at every sample (part frame, mm, s).

    radial_depth, axial_depth : (N,) mm (0 where the cutter is off the part); feed_dir :
    (N, 3) unit direction of the tip's motion; material_dir : (N, 3) unit direction from the
    tool axis towards the material, perpendicular to the axis; feed_per_tooth : (N,) mm;
    down : True for down (climb) milling; contact_height : (N,) mm above the tip of the
    middle of the flank contact; commanded_depth : (N,) mm, the radial depth the program
    asks for (negative where it runs clear of the stock, as a compensated path may), NaN
    off the part.
    """

    radial_depth: np.ndarray
    axial_depth: np.ndarray
    feed_dir: np.ndarray
    material_dir: np.ndarray
    feed_per_tooth: np.ndarray
    down: bool
    contact_height: np.ndarray
    commanded_depth: np.ndarray | None = None


def still_context(cell, tool, q: np.ndarray, t: np.ndarray, history: History | None):
    """The :class:`ExecutionContext` of the arm standing at joint values q (n, nq) rad at
    times t (n,) s, the spindle off (no wrench, no engagement), after ``history``: what a
    tracker measurement of the arm sees."""
    q = np.asarray(q, float)
    n = len(q)
    T_nom = cell.tool_in_part(cell.robot.fk_many(q))
    length = 0.0 if history is None else history.cut_length
    return ExecutionContext(
        np.asarray(t, float),
        q,
        T_nom,
        np.full(n, length),
        cell,
        tool,
        np.zeros((n, 6)),
        None,
        history,
    )


def compose_poses(T_nominal: np.ndarray, twists: list[np.ndarray]) -> np.ndarray:
    """T_actual (N, 4, 4) = exp(xi_k) ... exp(xi_1) T_nominal for the twists (N, 6) of the
    tool-pose effects, in order."""
    T = np.array(T_nominal, float)
    for xi in twists:
        T = se3.exp_se3_many(xi) @ T
    return T


@dataclass(frozen=True, eq=False)
class Execution:
    """What really happened along the program: T_part_tool (N, 4, 4) actual tool poses,
    radius (N,) effective cutter radius, wrench (N, 6) on the tool at its tip, context
    (the last ExecutionContext), iterations of the deflection/engagement coupling and
    whether it converged."""

    T_part_tool: np.ndarray
    radius: np.ndarray
    wrench: np.ndarray
    context: ExecutionContext
    iterations: int
    converged: bool


# Memoised: every execution of a program and every cut length asks for it again (65 times
# in one suggestion's 20 simulations, 56 ms each; a hit costs 0.6 ms).
def stock_along(stock, u: np.ndarray) -> np.ndarray:
    """(N,) mm: the material a recut meets above the design surface at foot parameters u
    (N,): the error an earlier cut ``stock`` (a :class:`cam.cutsim.CutResult`) left, its
    mean over the ruling (the cutter's whole flank is in contact), linear in u between
    its dexel columns."""
    grid = np.asarray(stock.error, float).reshape(stock.u.size, stock.v.size)
    return np.interp(np.asarray(u, float), stock.u, grid.mean(axis=1))


@memoized()
def nominal_engagement(program, part, stock=None) -> Engagement:
    """Engagement of the commanded path: on cutting samples the radial depth is the part
    file's allowance less the offset of the cutter's side from the design surface at the
    middle of the contact (so a compensated path, moved into or out of the material, cuts
    deeper or shallower), the full ruling as axial depth, feed and material directions
    from the path and the design surface. ``stock``: the cut a recut in the same clamping
    starts from (a :class:`cam.cutsim.CutResult`): the allowance is then what that cut
    left (:func:`stock_along`) instead of the part file's."""
    from cam.distance import signed_distance

    T = program.tcp_path()
    tip, k_up = T[:, :3, 3], -T[:, :3, 2]
    cl = program.cl
    i0 = np.clip(np.floor(program.cl_index).astype(int), 0, len(cl) - 1)
    i1 = np.clip(np.ceil(program.cl_index).astype(int), 0, len(cl) - 1)
    cutting = (cl.kind[i0] == CUT) & (cl.kind[i1] == CUT)
    feed_dir = np.gradient(tip, axis=0)
    feed_dir /= np.maximum(np.linalg.norm(feed_dir, axis=1, keepdims=True), 1e-300)
    fp = signed_distance(part.surface, tip)
    m = -fp.normal
    m = m - np.einsum("ni,ni->n", m, k_up)[:, None] * k_up
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    surface = part.surface
    axial = (
        surface.ruling_lengths(fp.u)
        if hasattr(surface, "ruling_lengths")
        else np.full(len(tip), part.tool.flute_length / 2)
    )
    tip_to_edge = np.abs(np.einsum("ni,ni->n", fp.foot - tip, k_up))
    rev = part.cutting.spindle_speed / (2 * np.pi)
    fz = program.feed / (rev * part.tool.flutes)
    height = np.minimum(tip_to_edge + axial / 2, part.tool.flute_length)
    side = signed_distance(part.surface, tip + height[:, None] * k_up).signed - part.tool.radius
    allowance = part.cutting.radial_depth if stock is None else stock_along(stock, fp.u)
    commanded = np.where(cutting, allowance - np.nan_to_num(side), np.nan)
    return Engagement(
        radial_depth=np.where(cutting, np.clip(commanded, 0.0, 2 * part.tool.radius), 0.0),
        axial_depth=np.where(cutting, axial, 0.0),
        feed_dir=feed_dir,
        material_dir=m,
        feed_per_tooth=fz,
        down=part.cutting.mode == "down",
        contact_height=height,
        commanded_depth=commanded,
    )


def _cut_length(tip: np.ndarray, eng: Engagement) -> np.ndarray:
    """(N,) mm the tip travelled on the part (whatever the depth) up to each sample."""
    cutting = np.isfinite(eng.commanded_depth)
    steps = np.linalg.norm(np.diff(tip, axis=0), axis=1) * cutting[1:]
    return np.concatenate([[0.0], np.cumsum(steps)])


def program_cut_length(program, part) -> float:
    """mm the cutter cuts along ``program`` (its tip's travel on the part): what a run
    adds to the cutter's wear (:attr:`History.cut_length`)."""
    return float(_cut_length(program.tcp_path()[:, :3, 3], nominal_engagement(program, part))[-1])


def execute(
    program,
    part,
    effects,
    *,
    iterations: int = 30,
    tol: float = 1e-7,
    arm=None,
    history: History | None = None,
    stock=None,
) -> Execution:
    """Run ``program`` for ``part`` with ``effects`` (in the order given for tool-pose
    effects). ``arm``: a model of the arm's own motion, called as arm(ctx) with the wrench
    of this iteration in ctx and returning the tool poses T_part_tool (N, 4, 4) it reaches
    (the dynamic model of :mod:`robotprog.dynamics`); tool-pose effects compose on them.
    None: the nominal poses (a rigid, perfectly controlled arm). ``history``: what the
    cell did before (heat, the cutter's earlier cut length; default a cold cell and a new
    cutter). ``stock``: the earlier cut a recut of the same part starts from
    (:func:`nominal_engagement`). Raises ValueError for an effect of an unknown stage."""
    T_nom = program.tcp_path()
    tip = T_nom[:, :3, 3]
    eng0 = nominal_engagement(program, part, stock)
    before = 0.0 if history is None else history.cut_length
    cut_length = before + _cut_length(tip, eng0)
    cutting = np.isfinite(eng0.commanded_depth)  # on the part, whatever the depth
    by_stage = {"cutting_force": [], "tool_pose": [], "tool_geometry": []}
    for e in effects:
        if e.stage not in by_stage:
            raise ValueError(f"{type(e).__name__} acts on an unknown stage {e.stage!r}")
        by_stage[e.stage].append(e)
    ctx = ExecutionContext(
        program.t,
        program.q,
        T_nom,
        cut_length,
        program.cell,
        part.tool,
        np.zeros((len(tip), 6)),
        eng0,
        history,
    )
    ae = eng0.radial_depth
    converged, done = False, 0
    T_act = T_nom
    for _ in range(iterations):
        done += 1
        ctx = replace(ctx, engagement=replace(eng0, radial_depth=ae))
        W = sum((e.apply(ctx) for e in by_stage["cutting_force"]), np.zeros((len(tip), 6)))
        ctx = replace(ctx, wrench=W)
        T_arm = T_nom if arm is None else arm(ctx)
        T_act = compose_poses(T_arm, [e.apply(ctx) for e in by_stage["tool_pose"]])
        # The cutter moved towards the material at the middle of the contact cuts deeper.
        h = eng0.contact_height[:, None]
        c_nom = tip - h * T_nom[:, :3, 2]
        c_act = T_act[:, :3, 3] - h * T_act[:, :3, 2]
        shift = np.einsum("ni,ni->n", c_act - c_nom, eng0.material_dir)
        ae_new = np.where(
            cutting, np.clip(eng0.commanded_depth + shift, 0.0, 2 * part.tool.radius), 0.0
        )
        if np.max(np.abs(ae_new - ae), initial=0.0) < tol:
            converged = True
            break
        ae = ae_new
    radius = part.tool.radius + sum(
        (e.apply(ctx) for e in by_stage["tool_geometry"]), np.zeros(len(tip))
    )
    return Execution(T_act, radius, ctx.wrench, ctx, done, converged)
