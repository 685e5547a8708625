"""Benchmark: the diagnosis with measurement plans over a pool of hidden effects.

Run on demand (``python -m tests.benchmarks.plan_pool [--cases 60] [--jobs 2]
[--update-docs]``; the table goes between docs/performance.md's ``bench:plan_pool``
markers). Cases cycle over the sample parts and both sample cells; each hides one effect of
the library (a thermal drift with tau 2 to 20 s, link lengths, joint offsets, a tilt,
runout, wear, the tool frame, gravity, backlash, a transmission error of a joint and
order drawn from its variants on the program) or, in three of every nine cases, two of
them, each at 2 to 8 times the floor (its signature's RMS at the measured points; a draw
that would need more than 80 % of a bound twenty times is scaled down to it), in a world
of the nominal model's effects with path noise and no gross outliers. Per case: one cut
diagnosed (the truth first, or named beside the first; a verdict naming one effect alone,
wrong); when the first does not stand alone or the cut is at the floor, the suggested
experiment (``--suggest``'s scoring; at the floor, what could hide behind the model) run
in the same world and diagnosed with the first cut (the truth first); for a
pair up to two, each suggested after the selection over the runs so far when the cut
alone does not call for one (at the floor: what could hide behind the selection), both
found by the selection over every run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

# One BLAS thread a worker, set before numpy starts its pool: the workers are the
# parallelism (with two BLAS threads each, a second thread ran at about 25 % and the two
# workers contended for the two cores).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PARTS = ("xiong2020-blade", "cylinder-section", "twisted-blade")
CELLS = ("kr210-flank.toml", "irb2400-holds-part.toml")
SINGLES = (
    "ThermalDrift",
    "LinkLengthErrors",
    "JointZeroOffsets",
    "SpindleTilt",
    "SpindleRunout",
    "ToolWear",
    "ToolFrameError",
    "GravityDeflection",
    "JointBacklash",
    "TransmissionError",
)
DEXELS = (100, 15)


def _setup(part_name: str, cell_file: str):
    from cam.part import load_part
    from compensation.model import load_model
    from compensation.sim import load_world
    from robotprog.cell import load_cell
    from robotprog.program import nominal_program

    part = load_part(ROOT / "samples" / part_name / "part.toml")
    cell = dataclasses.replace(load_cell(ROOT / "samples/cells" / cell_file), cycle=0.02)
    model = load_model(ROOT / "samples/models/nominal.toml")
    base = load_world(ROOT / "samples/worlds/default.toml", part)
    base = dataclasses.replace(
        base, tracker=dataclasses.replace(base.tracker, outlier_rate=0.0), dexels=DEXELS
    )
    return part, cell, nominal_program(part, cell), model, base


def _world(part, cell, model, base, hidden, seed):
    from compensation.effects import PathRepeatability
    from compensation.model import build_effects
    from compensation.sim import WorldEffect

    ws = [WorldEffect(e, False) for e in build_effects(model, part, cell)]
    ws += [WorldEffect(h, True) for h in hidden]
    ws.append(WorldEffect(PathRepeatability(sigma=0.005, seed=seed), False))
    return dataclasses.replace(base, effects=tuple(ws), seed=seed)


def _draw(rng, name, cmap, floor, k, capped=False, ctx=None):
    """An effect of class ``name`` whose signature at the points has RMS k * floor; None
    when that needs more than 80 % of a bound, unless ``capped`` (then scaled down to it).
    A transmission error takes a (joint, order) drawn from its variants on the program
    (``ctx``, its execution context)."""
    from compensation.effects import EFFECTS

    cls = {c.__name__: c for c in EFFECTS}[name]
    settings = {}
    if name == "TransmissionError" and ctx is not None:
        options = cls.variants(ctx)
        settings = options[int(rng.integers(len(options)))]
    e0 = cls(**settings)
    lo, hi = e0.bounds
    d = np.where(lo < 0, rng.uniform(-1, 1, lo.size), rng.uniform(0.3, 1, lo.size)) * hi
    if name == "ThermalDrift":
        d[:3] = rng.uniform(-1, 1, 3) * 0.1
        d[3] = rng.uniform(2.0, 20.0)
    scale = np.ones(lo.size, bool)
    if name == "ThermalDrift":
        scale[3] = False  # tau is drawn, the offsets scaled
    ref = e0.theta
    r = np.sqrt(np.mean(cmap.signature(e0, d, ref) ** 2))
    th = d.copy()
    th[scale] = d[scale] * k * floor / max(r, 1e-12)
    over = np.max(np.abs(th[scale]) / (0.8 * np.maximum(np.abs(lo), hi)[scale]))
    if over > 1 and not capped:
        return None
    if over > 1:  # the last try: as large as 80 % of the bounds allow (a smaller k)
        th[scale] /= over
    return cls(**settings, **dict(zip(cls().names, th, strict=True)))


def cases(n: int, seed: int = 2026) -> list[tuple]:
    """(part, cell, hidden names, case seed) of n cases."""
    out = []
    rng = np.random.default_rng(seed)
    for c in range(n):
        part, cell = PARTS[c % 3], CELLS[(c // 3) % 2]
        if (c // 3) % 3 == 2:  # three pairs in every nine cases, over every part and cell
            names = tuple(str(x) for x in rng.choice(SINGLES, 2, replace=False))
        else:
            names = (SINGLES[c % len(SINGLES)],)
        out.append((part, cell, names, 100 + c))
    return out


SEEDS = 2  # simulations per hypothesis and experiment in the suggestion (--seeds)


def run_case_safe(case) -> dict:
    """:func:`run_case`, or, when it raises, a row that counts the case as a miss and
    holds the error (one failing case does not lose the pool's other rows)."""
    import traceback

    try:
        return run_case(case)
    except Exception as exc:  # a benchmark row, not a product path: record, go on
        part_name, cell_file, names, _ = case
        return {
            "part": part_name,
            "cell": cell_file.removesuffix(".toml"),
            "hidden": list(names),
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=6),
        }


def run_case(case) -> dict:
    from compensation.diagnose import Z_CRIT, RunPoints, diagnose, select_effects
    from compensation.diagnose.suggest import new_runs, separated, suggest
    from compensation.sim import simulate

    part_name, cell_file, names, seed = case
    seeds = int(os.environ.get("ROBOMILL_POOL_SEEDS", SEEDS))
    t0 = time.perf_counter()
    part, cell, program, model, base = _setup(part_name, cell_file)
    rng = np.random.default_rng(seed)
    ref = diagnose(
        part,
        cell,
        simulate(part, cell, _world(part, cell, model, base, [], 999), program).points,
        model,
        program=program,
        dexels=DEXELS,
        check_top=False,
    )
    cmap, floor = ref.internals["contact_map"], ref.floor
    ctx = ref.internals["prediction"].execution.context
    hidden = []
    for name in names:
        for attempt in range(20):
            e = _draw(rng, name, cmap, floor, rng.uniform(2, 8), attempt == 19, ctx)
            if e is not None:
                hidden.append(e)
                break
    world = _world(part, cell, model, base, hidden, seed)
    sim = simulate(part, cell, world, program)
    d = diagnose(part, cell, sim.points, model, program=program, dexels=DEXELS, cache={})
    truth = set(names)
    top = d.candidates[0].name if d.candidates else None
    beside = {n for p in d.confusable if top in p["pair"] for n in p["pair"]}
    # One effect: it is first or named beside the first; a pair: one of them is.
    named = bool(top) and bool(truth & ({top} | beside))
    # A verdict naming one effect alone ("missing effect: X" or "partly explained by X",
    # nothing beside it) that is not the truth; "not explained" names none.
    said = d.proposed
    said_beside = {n for p in d.confusable if said in p["pair"] for n in p["pair"]} - {said}
    alone_wrong = said is not None and not said_beside and said not in truth
    row = {
        "part": part_name,
        "cell": cell_file.removesuffix(".toml"),
        "hidden": list(names),
        "top": top,
        "p_top": d.candidates[0].probability if d.candidates else None,
        "proposed": said,
        "verdict": d.verdict.split(":", 1)[0],
        "hidden_values": {type(h).__name__: h.theta.round(6).tolist() for h in hidden},
        "hidden_settings": {
            type(h).__name__: {"joint": h.joint, "order": h.order}
            for h in hidden
            if hasattr(h, "order")
        },
        "first": top in truth,
        "named": named,
        "alone_wrong": alone_wrong,
        "systematic": d.systematic,
    }
    first = RunPoints(sim.points, cell, program, None, "first")
    runs, dj, suggested = [first], d, []
    if len(truth) == 1:
        # At most one suggested experiment, when the first does not stand alone (at the
        # floor: what could hide behind the model).
        if not dj.systematic or not separated(dj):
            ranked = suggest(part, cell, runs, dj, dexels=DEXELS, seeds=seeds)
            if ranked:
                suggested.append(ranked[0].key)
                runs += new_runs(
                    part, cell, world, ranked[0].experiments, 1, tool_cut_mm=ranked[0].tool_cut_mm
                )
                dj = diagnose(part, cell, runs, model, dexels=DEXELS, cache={})
        row["first_after"] = bool(dj.candidates) and dj.candidates[0].name in truth
        row["found_after"] = row["first_after"]
        # At the floor with the truth added: no spatial pattern, no datum-frame offset left.
        c = next((c for c in dj.candidates if c.name in truth), None)
        row["at_floor_after"] = c is not None and max(c.z_after, c.offset_z_after) < Z_CRIT
    else:
        # Up to two experiments, each a session of its own, as a user would go: from the
        # cut, when its first does not stand alone, the experiment that separates the
        # competitors (``diagnose --suggest``); else, and after each experiment, the
        # selection over the runs and the experiment suggested from its last step
        # (``diagnose --select --suggest``: at the floor, what could hide behind it).
        sel = None
        for k in range(2):
            if k == 0 and dj.candidates and not separated(dj):
                basis, rivals = dj, None
            else:
                sel = select_effects(part, cell, runs, model, dexels=DEXELS)
                basis, rivals = sel.steps[-1], sel.rivals
            ranked = suggest(part, cell, runs, basis, dexels=DEXELS, seeds=seeds, rivals=rivals)
            if not ranked:
                break
            suggested.append(ranked[0].key)
            runs += new_runs(
                part, cell, world, ranked[0].experiments, k + 1, tool_cut_mm=ranked[0].tool_cut_mm
            )
            sel = None
        if sel is None:
            sel = select_effects(part, cell, runs, model, dexels=DEXELS)
        final = set(sel.steps[-1].model.effects) - set(model.effects)
        row["found_after"] = truth <= final
        row["first_after"] = row["found_after"]
        row["selected"] = sorted(final)
        row["at_floor_after"] = not sel.steps[-1].systematic
    row["suggested"] = suggested or None
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=SEEDS)
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--only", help="comma-separated case indices (a look at a few; no docs)")
    args = ap.parse_args()
    os.environ.setdefault("ROBOMILL_THREADS", "1")
    os.environ["ROBOMILL_POOL_SEEDS"] = str(args.seeds)
    t0 = time.perf_counter()
    pool = cases(args.cases)
    index = list(range(len(pool)))  # each case's number in the pool, as the rows say
    if args.only:
        index = [int(i) for i in args.only.split(",")]
        pool = [pool[i] for i in index]
        args.update_docs = False
    # Pairs first (they take four to ten times a single's time), so that the last case
    # to finish is a short one; each row printed as it comes (a stopped run keeps them).
    order = sorted(range(len(pool)), key=lambda i: -len(pool[i][2]))
    rows: list = [None] * len(pool)
    with ProcessPoolExecutor(args.jobs) as ex:
        futures = {ex.submit(run_case_safe, pool[i]): i for i in order}
        for fut in as_completed(futures):
            i = futures[fut]
            rows[i] = fut.result()
            print(json.dumps({"case": index[i], **rows[i]}), flush=True)
    wall = time.perf_counter() - t0
    singles = [r for r in rows if len(r["hidden"]) == 1]
    pairs = [r for r in rows if len(r["hidden"]) == 2]

    def frac(rs, key):
        k = sum(bool(r.get(key)) for r in rs)
        return f"{k} / {len(rs)}" if rs else "-"

    lines = [
        "| cases | from one cut: first | first or named beside it | named alone, wrong | "
        "with the suggested experiment: first (pairs: both found) |",
        "|---|---:|---:|---:|---:|",
        f"| one hidden effect | {frac(singles, 'first')} | {frac(singles, 'named')} | "
        f"{frac(singles, 'alone_wrong')} | {frac(singles, 'first_after')} |",
        f"| two hidden effects | - | {frac(pairs, 'named')} | {frac(pairs, 'alone_wrong')} | "
        f"{frac(pairs, 'found_after')} |",
        "",
        f"At the floor afterwards (the truth added; a pair: the selection's last step): "
        f"{frac(singles, 'at_floor_after')} single, {frac(pairs, 'at_floor_after')} pairs.",
        "",
        f"Measured on {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}: {len(rows)} cases "
        f"in {wall / 60:.1f} min with {args.jobs} processes, {args.seeds} simulations a "
        f"hypothesis in the suggestion (load average "
        f"{os.getloadavg()[0]:.1f} at the end; `python -m tests.benchmarks.plan_pool`).",
    ]
    failed = [r for r in rows if "error" in r]
    if failed:  # counted as misses above; said, so that a crash is not read as a miss
        lines.append("")
        lines.append(
            f"{len(failed)} case(s) stopped on an error (counted as misses): "
            + "; ".join(f"{'+'.join(r['hidden'])} on {r['part']}: {r['error']}" for r in failed)
        )
    from tests.benchmarks.readme import publish

    publish("plan_pool", "\n".join(lines), args.update_docs)


if __name__ == "__main__":
    main()
