"""RobotProgram, robot-program exports and `robomill program`."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from click.testing import CliRunner

from cam.part import load_part
from cam.plan import plan_tool_path
from compensation.cli import main
from robotprog.cell import load_cell
from robotprog.export import (
    read_joint_csv,
    read_krl,
    read_rapid,
    write_joint_csv,
    write_krl,
    write_rapid,
)
from robotprog.ik import solve_path
from robotprog.program import build_program
from tests.conftest import ROOT

CELL = ROOT / "samples" / "cells" / "kr210-flank.toml"
XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


@pytest.fixture(scope="module")
def program():
    cell = load_cell(CELL)
    cl = plan_tool_path(load_part(XIONG), check_grid=(20, 5)).cl
    return build_program(cell, cl, solve_path(cell, cl.tip, cl.axis))


def test_program_samples_the_cl_path_at_the_controller_cycle(program):
    cl = program.cl
    np.testing.assert_allclose(np.diff(program.t)[:-1], program.cycle, atol=1e-12)
    assert program.t[-1] == pytest.approx(cl.t[-1])
    # It starts and ends on the first and last CL pose ...
    T = program.tcp_path()
    np.testing.assert_allclose(T[[0, -1], :3, 3], cl.tip[[0, -1]], atol=1e-6)
    np.testing.assert_allclose(-T[[0, -1], :3, 2], cl.axis[[0, -1]], atol=1e-8)
    # ... and between CL stamps the tip moves on the chord between its neighbours.
    i = np.floor(program.cl_index).astype(int).clip(0, len(cl) - 2)
    f = (program.cl_index - i)[:, None]
    np.testing.assert_allclose(T[:, :3, 3], cl.tip[i] * (1 - f) + cl.tip[i + 1] * f, atol=1e-6)
    assert np.abs(np.diff(program.q, axis=0)).max() < 0.01
    rep = program.limit_report()
    assert not rep["position_violations"] and not rep["velocity_violations"]
    assert max(rep["velocity_ratio"]) < 1


def test_program_is_immutable_and_operations_return_new_programs(program, rng):
    with pytest.raises(ValueError):
        program.q[0, 0] = 1.0
    dq = rng.normal(0, 1e-3, program.q.shape)
    p2 = program.with_joint_correction(dq)
    assert p2 is not program
    np.testing.assert_allclose(p2.q, program.q + dq)
    with pytest.raises(ValueError, match="joint correction"):
        program.with_joint_correction(dq[:-1])
    p3 = program.resample(0.012)
    assert p3.cycle == 0.012 and program.cycle == 0.004
    np.testing.assert_allclose(p3.q[-1], program.q[-1], atol=1e-12)


def test_cartesian_correction_moves_the_tool_by_the_twist(program):
    xi = np.zeros((len(program), 6))
    xi[:, 0] = 0.1  # 0.1 mm along the part's x axis
    moved = program.with_cartesian_correction(xi)
    d = moved.tcp_path()[:, :3, 3] - program.tcp_path()[:, :3, 3]
    np.testing.assert_allclose(d, np.tile([0.1, 0, 0], (len(program), 1)), atol=1e-6)


def test_exports_round_trip_within_1e4_deg(program, tmp_path):
    q_deg = np.degrees(program.q)
    back = read_joint_csv(write_joint_csv(tmp_path / "j.csv", program))
    np.testing.assert_allclose(back.q_deg, q_deg, atol=1e-4)
    np.testing.assert_allclose(back.t, program.t, atol=1e-6)
    krl = write_krl(tmp_path / "krl", program, "xiong-blade", chunk=400)
    np.testing.assert_allclose(read_krl(krl[0]).q_deg, q_deg, atol=1e-4)
    mod = write_rapid(tmp_path / "x.mod", program, "xiong-blade", chunk=400)
    np.testing.assert_allclose(read_rapid(mod).q_deg, q_deg, atol=1e-4)


def test_krl_structure(program, tmp_path):
    files = write_krl(tmp_path, program, "xiong-blade", chunk=400)
    n_parts = math.ceil(len(program) / 400)
    assert len(files) == 2 + 2 * n_parts
    main_src = files[0].read_text()
    assert main_src.startswith("&ACCESS RVP\n&REL 1\nDEF xiong_blade()")
    assert main_src.rstrip().endswith("END")
    assert re.findall(r"^xiong_blade_\d{3}\(\)$", main_src, re.M) == [
        f"xiong_blade_{k:03d}()" for k in range(1, n_parts + 1)
    ]
    n_points = 0
    for src, dat in zip(files[2::2], files[3::2], strict=True):
        s, d = src.read_text(), dat.read_text()
        name = src.stem
        assert f"DEF {name}()" in s and s.rstrip().endswith("END")
        assert f"DEFDAT {name}" in d and d.rstrip().endswith("ENDDAT")
        decl = re.findall(
            r"^DECL E6AXIS (XP\d+)=\{A1 [-\d.]+,A2 [-\d.]+,A3 [-\d.]+,A4 [-\d.]+,"
            r"A5 [-\d.]+,A6 [-\d.]+,E1 0.0,E2 0.0,E3 0.0,E4 0.0,E5 0.0,E6 0.0\}$",
            d,
            re.M,
        )
        moves = re.findall(r"^PTP (XP\d+)( C_PTP)?$", s, re.M)
        assert [m[0] for m in moves] == decl and len(decl) <= 400
        assert all(len(x) <= 24 for x in [name, *decl])  # KRL identifier length
        n_points += len(decl)
    assert n_points == len(program)


def test_rapid_structure(program, tmp_path):
    text = write_rapid(tmp_path / "x.mod", program, "xiong-blade", chunk=400).read_text()
    assert text.startswith("MODULE xiong_blade\n") and text.rstrip().endswith("ENDMODULE")
    assert len(
        re.findall(
            r"^  CONST jointtarget jt\d+:=\[\[(?:[-\d.]+,){5}[-\d.]+\],"
            r"\[9E9,9E9,9E9,9E9,9E9,9E9\]\];$",
            text,
            re.M,
        )
    ) == len(program)
    moves = re.findall(
        r"^    MoveAbsJ jt(\d+), (v100, fine|v1000\\T:=0.004, z0), tool0;$", text, re.M
    )
    assert [int(m[0]) for m in moves] == list(range(len(program)))
    assert moves[0][1] == "v100, fine"
    assert text.count("ENDPROC") == 1 + math.ceil(len(program) / 400)


@pytest.mark.slow
def test_program_cli_on_every_sample_part(sample_part_path, tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "program",
            str(sample_part_path),
            "--cell",
            str(CELL),
            "-o",
            str(tmp_path),
            "--format",
            "csv,rapid",
        ],
    )
    assert res.exit_code == 0, res.output
    out = tmp_path / load_part(sample_part_path).name
    rep = json.loads((out / "program_report.json").read_text())
    assert rep["ik_position_error_max_mm"] < 1e-6 and rep["status_problems"] == {}
    assert (out / "joints.csv").exists() and not (out / "krl").exists()
    assert (out / "program_report.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_program_cli_names_unreachable_poses(tmp_path):
    # 3.3 m out: beyond what the arm reaches in any orientation, within the bound that
    # refuses a part before planning (a part 6 m out is refused there, tests/test_validation.py)
    text = CELL.read_text().replace("xyz = [1800.0, 0.0, 700.0]", "xyz = [3300.0, 0.0, 700.0]")
    cell = tmp_path / "far.toml"
    cell.write_text(text.replace("../robots/", str(CELL.parent.parent / "robots") + "/"))
    res = CliRunner().invoke(
        main, ["program", str(XIONG), "--cell", str(cell), "-o", str(tmp_path / "out")]
    )
    assert res.exit_code == 2
    assert "CL indices" in res.output and str(cell) in res.output
