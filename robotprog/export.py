"""Robot-program files: joint CSV, KUKA KRL (.src + .dat), ABB RAPID (.mod), and parsers
of robomill's own exports (so that round trips are tested).

Joint values are written in degrees with 6 decimals (1e-6 deg). Long programs are split
into subprograms of at most ``chunk`` points (controller memory); a main routine calls them
in order. KRL and RAPID move by axis targets: KRL ``PTP`` to ``E6AXIS`` points with
``C_PTP`` approximation, RAPID ``MoveAbsJ`` to ``jointtarget`` s with the time argument
``\\T`` set to the controller cycle; the joint CSV is the timed reference itself.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cam import atomic
from cam.errors import InputFileError
from robotprog.formats import PROGRAM_CHUNK, PROGRAM_FORMATS
from robotprog.program import RobotProgram

__all__ = [
    "PROGRAM_CHUNK",
    "PROGRAM_FORMATS",
    "JointFile",
    "program_name",
    "read_joint_csv",
    "read_krl",
    "read_rapid",
    "write_joint_csv",
    "write_krl",
    "write_program_files",
    "write_rapid",
]

CSV_HEADER = "# robomill-joints v1"


@dataclass(frozen=True, eq=False)
class JointFile:
    """What a parser reads back: time stamps (s, NaN where the format has none) and joint
    angles (N, n) in degrees, with the names of the joints."""

    t: np.ndarray
    q_deg: np.ndarray
    joints: tuple[str, ...]


def _ident(name: str, limit: int) -> str:
    s = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not s or not s[0].isalpha():
        s = "p_" + s
    return s[:limit]


def _joint_names(program: RobotProgram) -> list[str]:
    names = list(program.robot.model.names)[1:]
    return [re.sub(r"[^A-Za-z0-9_]", "_", n) for n in names]


def write_joint_csv(path: str | Path, program: RobotProgram) -> Path:
    """Joint trajectory CSV: ``t`` in s and the joints in degrees, one row per cycle."""
    names = _joint_names(program)
    lines = [
        CSV_HEADER,
        f"# robot: {program.robot.name}",
        f"# units: t s; joints deg; cycle {program.cycle:g} s",
        "t," + ",".join(names),
    ]
    q = np.degrees(program.q)
    lines += [
        f"{t:.6f}," + ",".join(f"{x:.6f}" for x in row) for t, row in zip(program.t, q, strict=True)
    ]
    return atomic.write_text(path, "\n".join(lines) + "\n")


def read_joint_csv(path: str | Path) -> JointFile:
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines()
    if not lines or lines[0] != CSV_HEADER:
        raise InputFileError(path, "", f"first line must be '{CSV_HEADER}'", 1)
    rows, names = [], None
    for no, line in enumerate(lines, start=1):
        if line.startswith("#") or not line.strip():
            continue
        if names is None:
            names = line.split(",")
            if names[0] != "t":
                raise InputFileError(path, "columns", "first column must be t", no)
            continue
        try:
            vals = [float(x) for x in line.split(",")]
        except ValueError:
            raise InputFileError(path, "", "values must be numbers", no) from None
        if len(vals) != len(names):
            raise InputFileError(path, "", f"expected {len(names)} values", no)
        rows.append(vals)
    a = np.array(rows)
    return JointFile(a[:, 0], a[:, 1:], tuple(names[1:]))


def _chunks(n: int, chunk: int) -> list[range]:
    if chunk < 1:
        raise ValueError("chunk must be at least 1")
    return [range(i, min(i + chunk, n)) for i in range(0, n, chunk)]


def write_krl(
    out_dir: str | Path, program: RobotProgram, name: str, chunk: int = PROGRAM_CHUNK
) -> list[Path]:
    """KUKA KRL: ``NAME.src``/``NAME.dat`` (main: calls the parts in order) and one
    ``NAME_NNN.src``/``.dat`` pair per chunk of at most ``chunk`` E6AXIS points."""
    out = Path(out_dir)
    base = _ident(name, 20)
    q = np.degrees(program.q)
    if q.shape[1] > 6:
        raise ValueError("KRL E6AXIS holds six robot axes")
    parts = _chunks(len(q), chunk)
    files = []
    header = "&ACCESS RVP\n&REL 1\n"
    for k, rng in enumerate(parts, start=1):
        sub = f"{base}_{k:03d}"
        src = [
            header + f"DEF {sub}()",
            f"; robomill: {program.robot.name}, points {rng.start}-{rng.stop - 1}",
        ]
        dat = [header + f"DEFDAT {sub}"]
        for j, i in enumerate(rng, start=1):
            axes = ",".join(f"A{a + 1} {q[i, a]:.6f}" for a in range(6))
            dat.append(f"DECL E6AXIS XP{j}={{{axes},E1 0.0,E2 0.0,E3 0.0,E4 0.0,E5 0.0,E6 0.0}}")
            src.append(f"PTP XP{j}" + (" C_PTP" if i < len(q) - 1 else ""))
        src.append("END")
        dat.append("ENDDAT")
        files.append(atomic.write_text(out / f"{sub}.src", "\n".join(src) + "\n"))
        files.append(atomic.write_text(out / f"{sub}.dat", "\n".join(dat) + "\n"))
    main = [
        header + f"DEF {base}()",
        f"; robomill: {program.robot.name}, {len(q)} points, cycle {program.cycle:g} s",
        "BAS(#INITMOV, 0)",
        "$ADVANCE = 3",
    ]
    main += [f"{base}_{k:03d}()" for k in range(1, len(parts) + 1)]
    main.append("END")
    files.insert(0, atomic.write_text(out / f"{base}.src", "\n".join(main) + "\n"))
    files.insert(1, atomic.write_text(out / f"{base}.dat", header + f"DEFDAT {base}\nENDDAT\n"))
    return files


def read_krl(src: str | Path) -> JointFile:
    """Axis targets of a robomill KRL export, in the order the main program runs them."""
    src = Path(src)
    main = src.read_text(encoding="utf-8")
    calls = re.findall(r"^\s*(\w+)\(\)\s*$", main, re.M)
    rows = []
    for sub in calls:
        dat = (src.parent / f"{sub}.dat").read_text(encoding="utf-8")
        body = (src.parent / f"{sub}.src").read_text(encoding="utf-8")
        points = {
            m.group(1): [float(m.group(a + 2)) for a in range(6)]
            for m in re.finditer(
                r"DECL E6AXIS (XP\d+)=\{A1 ([-\d.]+),A2 ([-\d.]+),A3 ([-\d.]+),A4 ([-\d.]+),"
                r"A5 ([-\d.]+),A6 ([-\d.]+)",
                dat,
            )
        }
        for m in re.finditer(r"^PTP (XP\d+)", body, re.M):
            rows.append(points[m.group(1)])
    q = np.array(rows)
    return JointFile(np.full(len(q), np.nan), q, tuple(f"A{i}" for i in range(1, 7)))


def write_rapid(
    path: str | Path,
    program: RobotProgram,
    name: str,
    chunk: int = PROGRAM_CHUNK,
    tool: str = "tool0",
) -> Path:
    """ABB RAPID module: one ``jointtarget`` per sample, ``PROC`` s of at most ``chunk``
    MoveAbsJ each (the first stops fine, the others use z0 and \\T := cycle), and ``main``."""
    base = _ident(name, 16)
    q = np.degrees(program.q)
    if q.shape[1] > 6:
        raise ValueError("a RAPID jointtarget holds six robot axes")
    parts = _chunks(len(q), chunk)
    lines = [
        f"MODULE {base}",
        f"  ! robomill: {program.robot.name}, {len(q)} points, cycle {program.cycle:g} s",
    ]
    for i, row in enumerate(q):
        axes = ",".join(f"{x:.6f}" for x in row)
        lines.append(f"  CONST jointtarget jt{i}:=[[{axes}],[9E9,9E9,9E9,9E9,9E9,9E9]];")
    lines += ["", "  PROC main()"] + [f"    {base}_{k:03d};" for k in range(1, len(parts) + 1)]
    lines.append("  ENDPROC")
    for k, rng in enumerate(parts, start=1):
        lines += ["", f"  PROC {base}_{k:03d}()"]
        for i in rng:
            if i == 0:
                lines.append(f"    MoveAbsJ jt{i}, v100, fine, {tool};")
            else:
                lines.append(f"    MoveAbsJ jt{i}, v1000\\T:={program.cycle:g}, z0, {tool};")
        lines.append("  ENDPROC")
    lines.append("ENDMODULE")
    return atomic.write_text(path, "\n".join(lines) + "\n")


def read_rapid(path: str | Path) -> JointFile:
    """Joint targets of a robomill RAPID export in the order main runs them."""
    text = Path(path).read_text(encoding="utf-8")
    targets = {
        m.group(1): [float(x) for x in m.group(2).split(",")]
        for m in re.finditer(r"CONST jointtarget (jt\d+):=\[\[([^\]]+)\]", text)
    }
    procs = dict(re.findall(r"PROC (\w+)\(\)\n(.*?)ENDPROC", text, re.S))
    rows = []
    for call in re.findall(r"^\s*(\w+);\s*$", procs.get("main", ""), re.M):
        rows += [targets[t] for t in re.findall(r"MoveAbsJ (jt\d+),", procs[call])]
    q = np.array(rows)
    return JointFile(np.full(len(q), np.nan), q, tuple(f"J{i}" for i in range(1, 7)))


def program_name(part_name: str) -> str:
    """The program's name for a part's name: a controller identifier (ASCII letters, digits
    and ``_``, a letter first, at most 24 characters as KRL allows), so also a safe file
    name whatever the part file's ``name`` holds."""
    return _ident(part_name, 24)


def write_program_files(
    out_dir: str | Path,
    program: RobotProgram,
    name: str,
    formats: tuple[str, ...] = PROGRAM_FORMATS,
    chunk: int = PROGRAM_CHUNK,
) -> list[Path]:
    """Write ``program`` in ``formats`` (of :data:`PROGRAM_FORMATS`) into ``out_dir``:
    ``joints.csv``, ``krl/NAME*.src|dat`` and ``rapid/NAME.mod``. Returns the files in
    that order."""
    out = Path(out_dir)
    files = []
    if "csv" in formats:
        files.append(write_joint_csv(out / "joints.csv", program))
    if "krl" in formats:
        files += write_krl(out / "krl", program, name, chunk)
    if "rapid" in formats:
        files.append(write_rapid(out / "rapid" / f"{name}.mod", program, name, chunk))
    return files
