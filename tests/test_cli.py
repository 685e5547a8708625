"""The robomill command line, end to end on every sample part."""

from __future__ import annotations

import json
import subprocess
import sys

import click
import numpy as np
import open3d as o3d
import pytest
import trimesh
from click.testing import CliRunner

from cam.part import load_part
from cam.surface import surface_area
from compensation.cli import COMMANDS, main


def test_version_and_help_on_every_command():
    runner = CliRunner()
    res = runner.invoke(main, ["--version"])
    assert res.exit_code == 0 and "robomill, version 0.1.0" in res.output
    res = runner.invoke(main, ["--help"])
    assert res.exit_code == 0
    ctx = click.Context(main)
    for name in main.list_commands(ctx):  # the lazy group imports each command here
        cmd = main.get_command(ctx, name)
        assert name in res.output
        sub = runner.invoke(main, [name, "--help"])
        assert sub.exit_code == 0 and cmd.get_short_help_str()[:20] in sub.output


def test_help_lists_the_commands_without_importing_them():
    # The registry's help is each command's own first paragraph, so the listing is the one
    # click writes from the commands themselves, at any terminal width.
    ctx = click.Context(main)
    for name, (target, help) in COMMANDS.items():
        cmd = main.get_command(ctx, name)
        assert cmd.callback.__module__ == target.partition(":")[0]
        for limit in (30, 45, 80, 200):
            stub = click.Command(name, help=help)
            assert stub.get_short_help_str(limit) == cmd.get_short_help_str(limit), name
    code = (
        "import sys; from compensation.cli import main\n"
        "try: main(['--help'])\n"
        "except SystemExit: pass\n"
        "heavy = {'numpy', 'scipy', 'cvxpy', 'trimesh', 'pinocchio', 'open3d', 'matplotlib',"
        " 'cam', 'robotprog', 'metrology', 'web'}\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "part-info" in run.stdout and "ui  " in run.stdout
    assert run.stdout.splitlines()[-1] == "[]"


def test_console_script_is_installed():
    exe = __import__("shutil").which(
        "robomill", path=str(__import__("pathlib").Path(sys.executable).parent)
    )
    assert exe is not None
    run = subprocess.run([exe, "--version"], capture_output=True, text=True, check=True)
    assert run.stdout.startswith("robomill, version")


def test_part_info_writes_meshes_and_facts(sample_part_path, tmp_path):
    res = CliRunner().invoke(main, ["part-info", str(sample_part_path), "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    part = load_part(sample_part_path)
    folder = tmp_path / part.name
    facts = json.loads((folder / "facts.json").read_text())
    assert facts["surface"]["area_mm2"] == pytest.approx(surface_area(part.surface))
    assert facts["mesh"]["chord_error_mm"] <= 0.01
    # A second reader (Open3D) sees the same mesh trimesh wrote.
    m = o3d.io.read_triangle_mesh(str(folder / "surface.ply"))
    assert len(m.triangles) == facts["mesh"]["faces"]
    stl = trimesh.load(folder / "surface.stl")
    assert stl.area == pytest.approx(facts["mesh"]["area_mm2"], rel=1e-6)
    assert np.asarray(m.vertices).min(axis=0) == pytest.approx(
        facts["surface"]["bbox_min_mm"], abs=0.05
    )
    assert not list(folder.glob(".*.tmp")), "temporary files left behind"
    assert f"{facts['surface']['area_mm2']:.3f} mm^2" in res.output


@pytest.mark.slow
def test_demo_runs_on_the_bundled_sample(tmp_path):
    res = CliRunner().invoke(main, ["demo", "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "xiong2020-blade" in res.output and "twist" in res.output
    assert (tmp_path / "xiong2020-blade" / "surface.ply").stat().st_size > 0
    # It ends with the diagnosis of the nominal model in the world that hides a 0.06 mm
    # spindle runout from it: the effect is named, added, and the residual falls.
    assert "missing effect: SpindleRunout" in res.output
    assert "verdict now: no systematic residual" in res.output


def test_json_output_is_parseable(sample_part_path):
    res = CliRunner().invoke(main, ["part-info", str(sample_part_path), "--json"])
    assert res.exit_code == 0
    assert json.loads(res.output)["part"] == load_part(sample_part_path).name
