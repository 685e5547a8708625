"""Validation of options and of world, CL, robot and cell files: a bad value is refused at
once with one message naming the option or field, the range and the unit (exit status 2,
no traceback, nothing written); a request too large for the memory limit is refused with
its size and the limit before the work."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cam.cl import CUT, CutterLocations, read_cl, write_cl
from cam.errors import InputFileError
from cam.limits import ResourceLimitError, check_size, memory_limit, parse_size
from cam.part import load_part
from compensation.cli import main
from compensation.sim import load_world
from robotprog.cell import load_cell
from robotprog.robot import load_robot
from tests.conftest import ROOT

SAMPLES = ROOT / "samples"
XIONG = str(SAMPLES / "xiong2020-blade" / "part.toml")
CELL = str(SAMPLES / "cells" / "kr210-flank.toml")
MODEL = str(SAMPLES / "models" / "nominal.toml")
WORLD = SAMPLES / "worlds" / "default.toml"
ROBOT = SAMPLES / "robots" / "kuka-kr210-r3100-2.toml"

# (command and its other arguments, option, bad value, what the message must name)
_P, _C = ["toolpath", XIONG], ["--cell", CELL]
OPTION_CASES = [
    (["part-info", XIONG], "--chord-tol", "nan", "mm"),
    (["part-info", XIONG], "--chord-tol", "0", "mm"),
    (_P, "--chord-tol", "-1", "mm"),
    (_P, "--chord-tol", "inf", "mm"),
    (_P, "--overrun", "-0.5", "mm"),
    (_P, "--overrun", "nan", "mm"),
    (_P, "--tol", "nan", "mm"),
    (_P, "--tol", "-1e-4", "mm"),
    (_P, "--max-iter", "0", "LP steps"),
    (_P, "--max-iter", "2.5", "LP steps"),
    (_P, "--grid", "1x10", "N_UxN_V"),
    (_P, "--grid", "20", "N_UxN_V"),
    (_P, "--check-grid", "nanx3", "N_UxN_V"),
    (["program", XIONG, *_C], "--chunk", "0", "points"),
    (["program", XIONG, *_C], "--chunk", "-5", "points"),
    (["loop", XIONG, *_C], "--iterations", "-1", "iterations"),
    (["loop", XIONG, *_C], "--iterations", "11", "iterations"),
    (["loop", XIONG, *_C], "--floor-runs", "nan", "runs"),
    (["measure-report", "p.csv", "--part", XIONG], "--probe-radius", "-1", "mm"),
    (["measure-report", "p.csv", "--part", XIONG], "--probe-radius", "nan", "mm"),
    (["measure-report", "p.csv", "--part", XIONG], "--reject", "nan", "robust sigmas"),
    (["measure-report", "p.csv", "--part", XIONG], "--reject", "-2", "robust sigmas"),
    (["measure-report", "p.csv", "--part", XIONG], "--reject", "0.5", "robust sigmas"),
    (["measure-report", "p.csv", "--part", XIONG], "--tolerance", "0", "mm"),
    (["measure-report", "p.csv", "--part", XIONG], "--tolerance", "inf", "mm"),
    (["measure-report", "p.csv", "--part", XIONG], "--lock", "tx,ty,tz,rx,ry,rz", "six"),
    (["measure-report", "p.csv", "--part", XIONG], "--lock", "tz,yaw", "tx, ty"),
    (["compensate", "p.csv", "--part", XIONG, *_C], "--jobs", "0", "processes"),
    (["compensate", "p.csv", "--part", XIONG, *_C], "--jobs", "nan", "processes"),
    (["diagnose", "p.csv", "--part", XIONG, *_C, "--model", MODEL], "--dexels", "1x1", "N_UxN_V"),
    (["ilc", XIONG, *_C], "--q-cutoff", "0", "Hz"),
    (["ilc", XIONG, *_C], "--q-cutoff", "nan", "Hz"),
    (["ilc", XIONG, *_C], "--q-cutoff", "200", "Nyquist"),  # 125 Hz at the 4 ms cycle
    (["ilc", XIONG, *_C], "--els-h", "0", "dimensionless"),
    (["ilc", XIONG, *_C], "--els-h", "-inf", "dimensionless"),
    (["ilc", XIONG, *_C], "--duration", "0", "s"),
    (["ilc", XIONG, *_C], "--duration", "nan", "s"),
    (["ilc", XIONG, *_C], "--duration", "0.01", "controller cycles"),
    (["ilc", XIONG, *_C], "--iterations", "0", "iterations"),
    (["track", XIONG, *_C], "--gain", "nan", "1/s"),
    (["track", XIONG, *_C], "--gain", "21", "1/s"),
    (["track", XIONG, *_C], "--settle", "-1", "s"),
    (["track", XIONG, *_C], "--settle", "inf", "s"),
    (["ui"], "--port", "70000", "port"),
    (["ui"], "--port", "-1", "port"),
    (["ui"], "--host", "256.1.1.1", "interface"),
    (["ui"], "--data-dir", "no-such-folder", "does not exist"),
]


def _refused(args: list[str], out, needles: tuple[str, ...]) -> str:
    """Run ``robomill ARGS -o OUT``: exit status 2, the needles in the output, no traceback,
    nothing written. Returns the output."""
    res = CliRunner().invoke(main, [*args, "-o", str(out)])
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit), res.exception  # not a traceback
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in res.output, res.output
    # The output folder's own bookkeeping (cam.outdir) may be there, nothing else.
    assert not [p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".robomill")]
    return res.output


@pytest.mark.parametrize(("args", "option", "value", "unit"), OPTION_CASES)
def test_a_bad_option_is_refused_naming_option_range_and_unit(tmp_path, args, option, value, unit):
    out = _refused([*args, option, value], tmp_path / "out", (f"'{option}'", unit))
    if value not in ("no-such-folder", "256.1.1.1"):
        assert value in out  # the value refused is shown


def test_a_good_value_passes_the_same_types():
    from compensation.cli.options import Dofs, Grid, Quantity

    q = Quantity("mm", 0.0, 10.0, min_open=True)
    assert q.convert("2.5", None, None) == 2.5 and q.convert(10, None, None) == 10.0
    assert Quantity("points", 1, 5, integer=True).convert("3", None, None) == 3
    assert Grid().convert("20X10", None, None) == (20, 10)
    assert Dofs().convert("tz, rz,tz", None, None) == ("tz", "rz")
    assert Dofs().convert("", None, None) == ()


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["toolpath", XIONG, "--grid", "100000x100000"], "--grid"),
        (["toolpath", XIONG, "--check-grid", "100000x50000"], "--check-grid"),
        (
            ["diagnose", "p.csv", "--part", XIONG, *_C, "--model", MODEL, "--dexels", "99999x9999"],
            "--dexels",
        ),
    ],
)
def test_a_grid_too_large_for_memory_is_refused_before_the_work(tmp_path, args, option):
    out = _refused(
        args, tmp_path / "out", (f"Invalid value for '{option}'", "ROBOMILL_MEMORY_LIMIT")
    )
    assert "more than the memory limit" in out


# --- the memory limit ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "n"),
    [
        ("4G", 4 * 2**30),
        ("512M", 512 * 2**20),
        ("2.5g", int(2.5 * 2**30)),
        ("1000", 1000),
        ("64KiB", 64 * 1024),
    ],
)
def test_memory_limit_from_the_environment(monkeypatch, text, n):
    assert parse_size(text) == n
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", text)
    assert memory_limit() == n


def test_memory_limit_default_is_half_the_physical_memory(monkeypatch):
    monkeypatch.delenv("ROBOMILL_MEMORY_LIMIT", raising=False)
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert memory_limit() == pytest.approx(physical / 2, rel=0.01)


@pytest.mark.parametrize("text", ["lots", "-4G", "0", "4X", "nan"])
def test_a_malformed_memory_limit_is_named(monkeypatch, text):
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", text)
    with pytest.raises(InputFileError, match="ROBOMILL_MEMORY_LIMIT"):
        memory_limit()


def test_check_size_names_the_size_and_the_limit(monkeypatch):
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", "1M")
    check_size(2**20, "exactly the limit")
    for n in (2**20 + 1, math.inf, math.nan):
        with pytest.raises(ResourceLimitError, match=r"1 MB \(ROBOMILL_MEMORY_LIMIT\)"):
            check_size(n, "a grid", "w.toml", "sampling.n_u")
    with pytest.raises(ResourceLimitError) as info:
        check_size(3 * 2**30, "a 10 x 10 grid", None, "--grid")
    assert str(info.value) == (
        "--grid: a 10 x 10 grid needs about 3 GB, more than the memory limit 1 MB "
        "(ROBOMILL_MEMORY_LIMIT)"
    )


# --- world files -----------------------------------------------------------------------


def _world(tmp_path, text: str):
    path = tmp_path / "w.toml"
    path.write_text(text)
    return load_world(path, load_part(XIONG))


def _sub(old: str, new: str) -> str:
    text = WORLD.read_text()
    assert old in text
    return text.replace(old, new, 1)


def _without(table: str) -> str:
    """The default world without ``[table]`` and its keys (the last tables of the file)."""
    text = WORLD.read_text()
    head, sep, rest = text.partition(f"[{table}]")
    assert sep
    tail = rest[rest.find("\n[") :] if "\n[" in rest else ""
    return head + tail


WORLD_CASES = [
    (_without("tracker"), "tracker", "missing table [tracker]"),
    (_without("sampling"), "sampling", "missing table [sampling]"),
    (WORLD.read_text()[: WORLD.read_text().index("[tracker]")], "tracker", "missing table"),
    (
        WORLD.read_text()[: WORLD.read_text().index("rpy_deg = [0.0, 0.0, 135.0]") + 12],
        "",
        "not valid TOML",
    ),
    (_sub("n_v = 7", "n_v = 7\nnu = 25"), "sampling.nu", "unknown key (allowed: n_u, n_v"),
    (_sub("outlier_rate = 0.005", "outlier_rate = 2"), "tracker.outlier_rate", "[0, 1)"),
    (_sub("outlier_rate = 0.005", "outlier_rate = nan"), "tracker.outlier_rate", "[0, 1)"),
    (_sub("outlier_rate = 0.005", "outlier_rate = -0.1"), "tracker.outlier_rate", "[0, 1)"),
    (_sub("outlier_rate = 0.005", "probe_radius = -1.0"), "tracker.probe_radius", "mm"),
    (_sub("outlier_rate = 0.005", "probe_accuracy = inf"), "tracker.probe_accuracy", "mm"),
    (_sub("outlier_rate = 0.005", "dt = 0.0"), "tracker.dt", "[0.001, 100000] s"),
    (_sub("outlier_rate = 0.005", "dt = 1e-12"), "tracker.dt", "[0.001, 100000] s"),
    (_sub("outlier_rate = 0.005", 'dt = "2"'), "tracker.dt", "got '2'"),
    (_sub("outlier_rate = 0.005", "colour = 1"), "tracker.colour", "unknown key"),
    (_sub("n_u = 25", "n_u = 1"), "sampling.n_u", "whole number in [2, inf) points"),
    (_sub("n_u = 25", "n_u = 12.5"), "sampling.n_u", "whole number"),
    (_sub("n_u = 25", "n_u = true"), "sampling.n_u", "got True"),
    (_sub("n_u = 25", "n_u = 1e9"), "sampling.n_u", "memory limit"),
    (_sub("datum_points = 48", "datum_points = 2"), "sampling.datum_points", "[3, inf)"),
    (_sub("datum_points = 48", "datum_points = 1e12"), "sampling.datum_points", "memory limit"),
    (
        _sub("n_v = 7", "n_v = 7\ndexels_u = 1000000\ndexels_v = 100000"),
        "sampling.dexels_u",
        "memory limit",
    ),
    (_sub("scatter = 0.05", "scatter = -0.05"), "effect[0].scatter", "[0, 1] (fraction)"),
    (_sub("scatter = 0.05", "scatter = 0.05\ncorr_time = 0.0"), "effect[0].corr_time", "s"),
    (_sub("scatter = 0.05", "scatter = 0.05\nseed = -3"), "effect[0].seed", "whole number"),
    (_sub("scale = 1.0", "scale = nan"), "effect[2].scale", "[0, 10]"),
    (_sub("scale = 1.0", 'scale = "big"'), "effect[2].scale", "got 'big'"),
    (
        _sub("scale = 1.0", "scale = 1.0\ndiameter_ratio = 2.0"),
        "effect[2].diameter_ratio",
        "(0, 1]",
    ),
    (_sub("c1 = 6.69e-7", "c1 = -6.69e-7"), "effect[1].c1", "rad/(N m)"),
    (_sub("hidden = true\nd1", 'hidden = "yes"\nd1'), "effect[3].hidden", "true or false"),
    (_sub("rate = 0.05", "rate = 0.05\nspeed = 3"), "effect[6].speed", "unknown key for ToolWear"),
    (_sub("ay = -3e-4", "ay = -3e-4\npivot = -35.0"), "effect[8].pivot", "mm"),
    (_sub('name = "default"', "name = 3"), "name", "must be a string"),
    (
        _without("sampling").replace("seed = 2026", "sampling = 3\nseed = 2026"),
        "sampling",
        "must be a table",
    ),
]


@pytest.mark.parametrize(("text", "field", "problem"), WORLD_CASES)
def test_a_bad_world_file_is_refused_naming_field_and_line(tmp_path, text, field, problem):
    with pytest.raises(InputFileError) as info:
        _world(tmp_path, text)
    err = info.value
    assert err.field == field and problem in err.problem, str(err)
    assert err.line is not None, str(err)
    if field and "missing" not in problem and "memory" not in problem:
        key = field.rsplit(".", 1)[-1]
        assert key in text.splitlines()[err.line - 1], (err.line, str(err))


def test_a_missing_table_is_said_at_the_end_of_a_truncated_file(tmp_path):
    text = WORLD.read_text()[: WORLD.read_text().index("[tracker]")]
    with pytest.raises(InputFileError) as info:
        _world(tmp_path, text)
    assert info.value.line == len(text.splitlines())


def test_the_memory_limit_applies_to_a_world_plan(tmp_path, monkeypatch):
    from cam.limits import BYTES_PER_DEXEL, BYTES_PER_PROBE_POINT, format_bytes

    limit = 200 * 30 * BYTES_PER_DEXEL + 1  # the default dexel grid just fits
    monkeypatch.setenv("ROBOMILL_MEMORY_LIMIT", str(limit))
    _world(tmp_path, WORLD.read_text())
    n_u = limit // (7 * BYTES_PER_PROBE_POINT) + 1  # a plan of 7 rows just too large
    need = format_bytes(n_u * 7 * BYTES_PER_PROBE_POINT)
    with pytest.raises(ResourceLimitError, match=rf"a {n_u} x 7 probing plan needs about {need}"):
        _world(tmp_path, _sub("n_u = 25", f"n_u = {n_u}"))


def test_the_sample_worlds_pass(tmp_path):
    part = load_part(XIONG)
    for path in (WORLD, SAMPLES / "worlds" / "one-hidden.toml"):
        w = load_world(path, part)
        assert w.plan == (25, 7) and w.datum_points == 48 and w.tracker.outlier_rate == 0.005


def test_simulate_refuses_a_bad_world_in_one_line(tmp_path):
    world = tmp_path / "w.toml"
    world.write_text(_sub("outlier_rate = 0.005", "outlier_rate = 2"))
    out = _refused(
        ["simulate", XIONG, "--cell", CELL, "--world", str(world)],
        tmp_path / "out",
        ("w.toml:", "tracker.outlier_rate", "[0, 1)"),
    )
    assert out.count("\n") == 1


def test_a_tracker_refuses_a_negative_probe_radius():
    from metrology.tracker import Tracker

    for kw in ({"probe_radius": -1.0}, {"outlier_rate": 1.0}, {"dt": math.nan}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            Tracker(np.eye(4), **kw)


# --- CL files --------------------------------------------------------------------------


def _cl_text(tmp_path) -> str:
    n = 4
    tip = np.column_stack([np.linspace(0, 30, n), np.zeros(n), np.zeros(n)])
    axis = np.tile([0.0, 0.0, 1.0], (n, 1))
    cl = CutterLocations(
        t=np.linspace(0, 3, n),
        s=np.linspace(0, 30, n),
        tip=tip,
        axis=axis,
        feed=np.full(n, 10.0),
        kind=np.full(n, CUT, dtype=np.int8),
        u=np.full(n, np.nan),
    )
    return write_cl(tmp_path / "good.csv", cl).read_text()


def _rows(text: str) -> tuple[list[str], list[int]]:
    lines = text.splitlines()
    data = [i for i, x in enumerate(lines) if x[:1].isdigit()]
    return lines, data


def _one_pose(text):
    lines, data = _rows(text)
    return "\n".join(lines[: data[0] + 1]) + "\n"


def _all_equal(text):
    lines, data = _rows(text)
    first = lines[data[0]].split(",")
    for k, i in enumerate(data):
        lines[i] = ",".join([str(k), f"{k:.1f}", *first[2:]])
    return "\n".join(lines) + "\n"


def _feed(value):
    def change(text):
        lines, data = _rows(text)
        parts = lines[data[2]].split(",")
        lines[data[2]] = ",".join([*parts[:9], value])
        return "\n".join(lines) + "\n"

    return change


CL_CASES = [
    (_one_pose, "", "one pose"),
    (_all_equal, "x,y,z,i,j,k", "all poses are equal"),
    (_feed("0"), "feed", "> 0 mm/min"),
    (_feed("-600"), "feed", "> 0 mm/min"),
    (_feed("nan"), "feed", "NaN"),
]


@pytest.mark.parametrize(("change", "field", "problem"), CL_CASES)
def test_a_bad_cl_file_is_refused_with_line_and_field(tmp_path, change, field, problem):
    text = _cl_text(tmp_path)
    read_cl(tmp_path / "good.csv")  # the unchanged file reads
    path = tmp_path / "bad.csv"
    path.write_text(change(text))
    with pytest.raises(InputFileError) as info:
        read_cl(path)
    assert info.value.field == field and problem in info.value.problem
    assert info.value.line is not None


def test_a_cl_file_that_is_not_utf8_is_refused_with_its_line(tmp_path):
    text = _cl_text(tmp_path)
    lines = text.splitlines()
    lines[5] = lines[5] + "\xff"
    path = tmp_path / "latin1.csv"
    path.write_bytes("\n".join(lines).encode("latin-1"))
    with pytest.raises(InputFileError, match="not UTF-8") as info:
        read_cl(path)
    assert info.value.line == 6


def test_program_refuses_a_bad_cl_file_and_writes_no_program(tmp_path):
    path = tmp_path / "cl.csv"
    path.write_text(_feed("0")(_cl_text(tmp_path)))
    out = _refused(
        ["program", XIONG, "--cell", CELL, "--toolpath", str(path)],
        tmp_path / "out",
        ("cl.csv:", ": feed: must be > 0 mm/min"),
    )
    assert out.count("\n") == 1


# --- robot and cell files --------------------------------------------------------------


def _robot_with_urdf(tmp_path, urdf_text: str | None):
    text = ROBOT.read_text()
    assert 'urdf = "kuka-kr210-r3100-2.urdf"' in text
    robot = tmp_path / "robot.toml"
    robot.write_text(text.replace('urdf = "kuka-kr210-r3100-2.urdf"', 'urdf = "arm.urdf"'))
    if urdf_text is not None:
        (tmp_path / "arm.urdf").write_text(urdf_text)
    return robot


@pytest.mark.parametrize(
    ("urdf", "problem"),
    [
        (None, "not found"),
        ('<robot name="x"><link', "not valid XML"),
        (
            '<robot name="x"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
            '<child link="b"/></joint></robot>',
            "not a valid URDF",
        ),
    ],
)
def test_a_missing_or_broken_urdf_names_the_robot_file_and_the_urdf(tmp_path, capfd, urdf, problem):
    robot = _robot_with_urdf(tmp_path, urdf)
    with pytest.raises(InputFileError) as info:
        load_robot(robot)
    err = info.value
    assert err.path == str(robot) and err.field == "urdf" and "arm.urdf" in err.problem
    assert problem in err.problem and err.line is not None
    assert capfd.readouterr().err == ""  # urdfdom's own complaint is in the message only


def test_a_cell_with_a_broken_urdf_is_one_line(tmp_path):
    _robot_with_urdf(tmp_path, '<robot name="x"><link')
    cell = tmp_path / "cell.toml"
    cell.write_text(
        Path(CELL)
        .read_text()
        .replace('robot = "../robots/kuka-kr210-r3100-2.toml"', 'robot = "robot.toml"')
    )
    out = _refused(
        ["program", XIONG, "--cell", str(cell)], tmp_path / "out", ("robot.toml:", ": urdf: ")
    )
    assert out.count("\n") == 1


@pytest.mark.parametrize("cycle", ["1e-9", "0.0", "nan", "2.0", '"fast"'])
def test_a_controller_cycle_out_of_range_is_refused(tmp_path, cycle):
    text = Path(CELL).read_text().replace("../robots/", str(SAMPLES / "robots") + "/")
    assert "controller_cycle_s = 0.004" in text
    path = tmp_path / "cell.toml"
    path.write_text(text.replace("controller_cycle_s = 0.004", f"controller_cycle_s = {cycle}"))
    with pytest.raises(InputFileError, match=r"controller_cycle_s: needs .*\[0.0001, 1\) s"):
        load_cell(path)


# --- the UI's server -------------------------------------------------------------------


def test_ui_says_when_a_busy_port_moved(monkeypatch, tmp_path):
    import signal
    import time

    import web.app

    class FakeApp:
        port, url = 8081, "http://127.0.0.1:8081/"

        def stop(self):
            pass

    def interrupted(_s):
        raise KeyboardInterrupt

    monkeypatch.setattr(web.app, "start_ui", lambda **kw: FakeApp())
    monkeypatch.setattr(time, "sleep", interrupted)
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # the test process keeps its own
    res = CliRunner().invoke(main, ["ui", "--port", "8080", "-o", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert "port 8080 is busy; serving on port 8081 instead" in res.output
    res = CliRunner().invoke(main, ["ui", "--port", "8081", "-o", str(tmp_path / "o")])
    assert "busy" not in res.output


def test_the_default_limit_follows_an_address_space_limit(monkeypatch):
    import resource

    monkeypatch.delenv("ROBOMILL_MEMORY_LIMIT", raising=False)
    vm = next(
        int(x.split()[1]) * 1024
        for x in Path("/proc/self/status").read_text().splitlines()
        if x.startswith("VmSize:")
    )
    cap = vm + 3 * 2**30  # what `ulimit -v` would leave: 3 GB more
    monkeypatch.setattr(resource, "getrlimit", lambda which: (cap, resource.RLIM_INFINITY))
    assert memory_limit() == pytest.approx(1.5 * 2**30, rel=0.01)


def test_a_cl_file_of_another_part_or_unit_is_refused(tmp_path):
    from cam.cl import check_cl_for_part

    part = load_part(XIONG)
    n = 3
    lo, hi = part.stock.min, part.stock.max
    tip = lo + np.linspace(0.2, 0.8, n)[:, None] * (hi - lo)  # inside the stock box
    cl = CutterLocations(
        t=np.arange(n, dtype=float),
        s=np.arange(n, dtype=float),
        tip=tip,
        axis=np.tile([0.0, 0.0, 1.0], (n, 1)),
        feed=np.full(n, 10.0),
        kind=np.full(n, CUT, dtype=np.int8),
        u=np.full(n, np.nan),
    )
    mine = write_cl(tmp_path / "mine.csv", cl, {"part": part.name})
    check_cl_for_part(mine, read_cl(mine), part)
    other = write_cl(tmp_path / "other.csv", cl, {"part": "twisted-blade"})
    with pytest.raises(InputFileError, match="planned for 'twisted-blade'") as info:
        check_cl_for_part(other, read_cl(other), part)
    assert info.value.field == "part" and info.value.line is not None
    scaled = dataclasses.replace(cl, tip=cl.tip * 1000.0)
    metres = write_cl(tmp_path / "m.csv", scaled)
    with pytest.raises(InputFileError, match="outside the part's stock box"):
        check_cl_for_part(metres, read_cl(metres), part)


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("stiffness_nm_per_rad = 6.58e6", "stiffness_nm_per_rad = -6.58e6", "stiffness"),
        ("stiffness_nm_per_rad = 6.58e6", "stiffness_nm_per_rad = 0.0", "stiffness"),
        ("mass_kg = 768.0", "mass_kg = -768.0", "mass_kg"),
    ],
)
def test_a_robot_refuses_a_stiffness_or_mass_out_of_range(tmp_path, old, new, field):
    text = ROBOT.read_text()
    assert old in text
    path = tmp_path / "robot.toml"
    path.write_text(text.replace(old, new, 1))
    (tmp_path / "kuka-kr210-r3100-2.urdf").write_text(
        (SAMPLES / "robots" / "kuka-kr210-r3100-2.urdf").read_text()
    )
    with pytest.raises(InputFileError, match=field) as info:
        load_robot(path)
    assert info.value.line is not None


@pytest.mark.parametrize(
    "xyz", ["[9000.0, 0.0, 700.0]", "[1.8e6, 0.0, 700.0]", "[1e300, 0.0, 0.0]"]
)
@pytest.mark.parametrize("command", ["program", "simulate", "track"])
def test_a_part_out_of_reach_is_refused_before_the_work(tmp_path, xyz, command):
    text = Path(CELL).read_text().replace("../robots/", str(SAMPLES / "robots") + "/")
    assert "xyz = [1800.0, 0.0, 700.0]" in text
    cell = tmp_path / "cell.toml"
    cell.write_text(text.replace("xyz = [1800.0, 0.0, 700.0]", f"xyz = {xyz}"))
    out = _refused(
        [command, XIONG, "--cell", str(cell)],
        tmp_path / "out",
        ("cell.toml:", ": part: the part is out of the robot's reach", "reaches at most"),
    )
    assert out.count("\n") == 1


def test_the_sample_cells_reach_the_sample_parts():
    from robotprog.ik import check_part_in_reach

    for cell in sorted((SAMPLES / "cells").glob("*.toml")):
        for part in sorted(SAMPLES.glob("*/part.toml")):
            check_part_in_reach(load_cell(cell), load_part(part))
