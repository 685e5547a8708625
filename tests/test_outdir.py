"""Output safety (cam/outdir.py and its CLI wiring): names from files become safe file
names, every write lies under the output folder, no input and no file of the user's is
written over, an unwritable or busy folder is one line with exit status 2, files follow the
umask."""

from __future__ import annotations

import fcntl
import json
import os
import re
import stat
import subprocess
import sys
import unicodedata
from pathlib import Path

import pytest
from click.testing import CliRunner

from cam import atomic
from cam.errors import InputFileError
from cam.outdir import LOCK_NAME, MANIFEST_NAME, NAME_LIMIT, OutputFolder, WriteRule, safe_name
from compensation.cli import main
from tests.conftest import CELL, ROOT, WORLD

XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"

NASTY = ["../../x", "/abs/x", "a/b", "a\\b", "..", ".", ".hidden", "a\x00b\n\x1b[2J", "", "CON"]


def _files(root: Path) -> dict[Path, bytes]:
    """Every file under ``root`` with its bytes."""
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and not p.is_symlink()}


def _renamed_part(folder: Path, name: str) -> Path:
    """A copy of the xiong blade's part file in ``folder`` whose ``name`` is ``name``."""
    folder.mkdir(parents=True, exist_ok=True)
    text = XIONG.read_text()
    line = f"name = {json.dumps(name)}"
    new, n = re.subn(r'(?m)^name = "xiong2020-blade"$', lambda _m: line, text)
    assert n == 1
    path = folder / "part.toml"
    path.write_text(new)
    return path


def _run(args: list) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_error_line(res, *needles: str) -> str:
    """The run ended with exit status 2 and one ``robomill: error:`` line holding
    ``needles``, without a traceback; returns that line."""
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and isinstance(res.exception, SystemExit)
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("robomill: error: "), res.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# --- safe_name ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", [*NASTY, "x" * 300, "é" * 150], ids=repr)
def test_safe_name_is_one_plain_component_inside_its_folder(name, tmp_path):
    s = safe_name(name)
    assert s == safe_name(name)  # the same on every run
    assert s and len(s) <= NAME_LIMIT
    assert "/" not in s and "\\" not in s and ".." not in s and not s.startswith(".")
    assert not any(unicodedata.category(c).startswith("C") for c in s)
    # The operating system agrees: the file lands directly in the folder.
    target = atomic.write_text(tmp_path / s, "x")
    assert target.resolve().parent == tmp_path.resolve()
    assert [p.name for p in tmp_path.iterdir()] == [s]


def test_safe_name_keeps_plain_names_and_keeps_changed_ones_apart():
    for plain in ("xiong2020-blade", "twisted-blade", "blade 1 (é)", "points_2"):
        assert safe_name(plain) == plain
    changed = [safe_name(n) for n in NASTY]
    assert len(set(changed)) == len(changed)  # "a/b" and "a\\b" do not meet
    assert safe_name("", "part").startswith("part-")


# --- what a command writes with a hostile part name --------------------------------------


def _layout(tmp_path: Path, name: str):
    """tmp_path/in/part.toml named ``name``; output folder tmp_path/a/b/out, so that a
    name climbing two levels would land in tmp_path/a."""
    part = _renamed_part(tmp_path / "in", name)
    out = tmp_path / "a" / "b" / "out"
    return part, out


def _assert_only_under(tmp_path: Path, before: dict, out: Path) -> None:
    after = _files(tmp_path)
    new = {p for p in after if p not in before or after[p] != before[p]}
    outside = sorted(str(p) for p in new if not p.is_relative_to(out))
    assert not outside, outside
    assert all(after[p] == data for p, data in before.items())  # no input changed


def test_part_info_toolpath_program_write_only_inside_out_with_valid_names(tmp_path):
    part, out = _layout(tmp_path, "../../x")
    before = _files(tmp_path)
    assert _run(["part-info", part, "-o", out]).exit_code == 0
    coarse = ["--grid", "4x2", "--check-grid", "10x3", "--max-iter", "3"]  # cheap, same names
    res = _run(["toolpath", part, *coarse, "-o", out])
    assert res.exit_code == 0, res.output
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    assert folder.name == safe_name("../../x", "part")
    res = _run(["program", part, "--cell", CELL, "--toolpath", folder / "cl.csv", "-o", out])
    assert res.exit_code == 0, res.output
    _assert_only_under(tmp_path, before, out)
    assert not (tmp_path / "a" / "x").exists()
    # The controller files: inside the part's folder, with identifiers KRL / RAPID accept.
    (mod,) = (folder / "rapid").glob("*.mod")
    module = re.search(r"(?m)^MODULE (\S+)", mod.read_text()).group(1)
    assert re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,31}", module)
    assert re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*\.mod", mod.name)
    srcs = sorted((folder / "krl").glob("*.src"))
    assert srcs
    for src in srcs:
        assert re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,23}\.src", src.name)
        defs = re.findall(r"(?m)^(?:GLOBAL )?DEF (\w+)\(", src.read_text())
        assert defs and all(re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,23}", d) for d in defs)


def test_an_absolute_part_name_stays_inside_out(tmp_path):
    escape = tmp_path / "abs" / "x"
    part, out = _layout(tmp_path, str(escape))
    before = _files(tmp_path)
    assert _run(["part-info", part, "-o", out]).exit_code == 0
    assert not escape.exists() and not escape.parent.exists()
    _assert_only_under(tmp_path, before, out)


@pytest.mark.slow
def test_simulate_and_compensate_write_only_inside_out(tmp_path):
    part, out = _layout(tmp_path, "../../x")
    before = _files(tmp_path)
    res = _run(["simulate", part, "--cell", CELL, "-o", out])
    assert res.exit_code == 0, res.output
    (points,) = out.rglob("points.csv")
    _assert_only_under(tmp_path, before, out)
    out2 = tmp_path / "a" / "b" / "comp"
    before = _files(tmp_path)
    res = _run(["compensate", points, "--part", part, "--cell", CELL, "-o", out2])
    assert res.exit_code == 0, res.output
    _assert_only_under(tmp_path, before, out2)
    (mod,) = out2.rglob("*.mod")
    assert mod.is_relative_to(out2)


# --- the output folder -------------------------------------------------------------------


def test_a_users_file_in_the_output_folder_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "comp"
    out.mkdir()
    mine = out / "summary.csv"
    mine.write_text("my own table\n")
    res = _run(["compensate", tmp_path / "none.csv", "--part", XIONG, "--cell", CELL, "-o", out])
    line = _one_error_line(res, "summary.csv", "did not write", "-o")
    assert line.startswith(f"robomill: error: {out}/:") or "comp/:" in line
    assert mine.read_text() == "my own table\n"
    assert {p.name for p in out.iterdir()} <= {"summary.csv", LOCK_NAME}


def test_a_measured_file_in_simulates_folder_is_refused(tmp_path):
    folder = tmp_path / "out" / "xiong2020-blade"
    folder.mkdir(parents=True)
    (folder / "points.csv").write_text("measured on the real machine\n")
    res = _run(["simulate", XIONG, "--cell", CELL, "-o", tmp_path / "out"])
    _one_error_line(res, "xiong2020-blade/points.csv")
    assert (folder / "points.csv").read_text() == "measured on the real machine\n"


def test_rerun_into_the_same_folder_works_and_an_edited_output_is_foreign(tmp_path):
    out = tmp_path / "out"
    for _ in range(2):
        res = _run(["part-info", XIONG, "-o", out])
        assert res.exit_code == 0, res.output
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    facts = out / "xiong2020-blade" / "facts.json"
    assert manifest["open"] is None
    assert manifest["files"]["xiong2020-blade/facts.json"]["size"] == facts.stat().st_size
    facts.write_text(facts.read_text().replace("{", "{ ", 1))  # the user edits it
    edited = facts.read_text()
    _one_error_line(_run(["part-info", XIONG, "-o", out]), "xiong2020-blade/facts.json")
    assert facts.read_text() == edited


def test_an_earlier_run_into_a_subfolder_is_robomills_too(tmp_path):
    out = tmp_path / "out"
    assert _run(["part-info", XIONG, "-o", out / "earlier"]).exit_code == 0
    res = _run(["part-info", XIONG, "-o", out])
    assert res.exit_code == 0, res.output
    (out / "earlier" / "xiong2020-blade" / "facts.json").write_text("{}\n")
    _one_error_line(_run(["part-info", XIONG, "-o", out]), "earlier/xiong2020-blade/facts.json")


def test_the_files_of_a_killed_run_are_robomills_on_the_rerun(tmp_path):
    out = tmp_path / "out"
    code = (
        "import os, signal, sys\n"
        "from cam import atomic\n"
        "from cam.outdir import OutputFolder\n"
        "g = OutputFolder(sys.argv[1]).__enter__()\n"
        "atomic.write_text(g.root / 'half' / 'a.txt', 'a')\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    run = subprocess.run([sys.executable, "-c", code, str(out)], cwd=ROOT, timeout=60)
    assert run.returncode == -9
    assert json.loads((out / MANIFEST_NAME).read_text())["open"] is not None
    with OutputFolder(out) as g:
        atomic.write_text(g.root / "half" / "a.txt", "b")
    files = json.loads((out / MANIFEST_NAME).read_text())["files"]
    assert list(files) == ["half/a.txt"]


def test_an_input_in_the_output_folder_is_never_overwritten(tmp_path):
    out = tmp_path / "out"
    # Files robomill itself wrote there earlier (so they are not foreign) ...
    with OutputFolder(out):
        pts = atomic.write_text(out / "pts" / "pts.csv", "# robomill-points v1\n")
        world = atomic.write_bytes(out / "xiong2020-blade" / "world.toml", WORLD.read_bytes())
    # ... as inputs of a command that would write into their folder: refused before work.
    res = _run(["measure-report", pts, "--part", XIONG, "-o", out])
    _one_error_line(res, "pts/pts.csv", "input file")
    res = _run(["simulate", XIONG, "--cell", CELL, "--world", world, "-o", out])
    _one_error_line(res, "world.toml", "input file")
    assert pts.read_text() == "# robomill-points v1\n" and world.read_bytes() == WORLD.read_bytes()


def test_the_write_rule_refuses_outside_paths_symlinks_and_inputs(tmp_path):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    elsewhere.mkdir()
    inp = tmp_path / "out" / "in.csv"
    with OutputFolder(out, inputs=[inp]) as g:
        (out / "link").symlink_to(elsewhere, target_is_directory=True)
        for bad in (tmp_path / "x.txt", out / ".." / "x.txt", out / "link" / "x.txt", inp):
            with pytest.raises(InputFileError):
                atomic.write_text(bad, "no")
        assert atomic.write_text(out / "sub" / "ok.txt", "yes").read_text() == "yes"
        assert out.resolve() / "sub" / "ok.txt" in g.rule.written
    assert not list(elsewhere.iterdir()) and not (tmp_path / "x.txt").exists()
    # A rule is picklable (what a worker process gets) and checks the same.
    import pickle

    rule = pickle.loads(pickle.dumps(WriteRule(out, (inp,))))
    with pytest.raises(InputFileError):
        rule.check(inp)
    # Without a guard, writes are as before: anywhere.
    assert atomic.write_text(tmp_path / "free.txt", "x").exists()


def test_an_unwritable_output_folder_is_one_line(tmp_path):
    blocker = tmp_path / "somefile"
    blocker.write_text("a file where a folder should be\n")
    res = _run(["part-info", XIONG, "-o", blocker / "sub"])
    _one_error_line(res, "somefile/sub/", "cannot write the output folder")
    assert blocker.read_text() == "a file where a folder should be\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_output_folder_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = _run(["part-info", XIONG, "-o", ro / "sub"])
        _one_error_line(res, "cannot write the output folder (Permission denied)")
    finally:
        ro.chmod(0o755)


def test_an_output_folder_in_use_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with open(out / LOCK_NAME, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        res = _run(["part-info", XIONG, "-o", out])
        _one_error_line(res, "in use by another robomill run")
    assert not (out / "xiong2020-blade").exists()
    assert _run(["part-info", XIONG, "-o", out]).exit_code == 0  # released: fine again


_HOLD = (
    "import sys, time; from cam.outdir import OutputFolder\n"
    "with OutputFolder(sys.argv[1], command='hold'):\n"
    "    print('held', flush=True)\n"
    "    sys.stdin.read()\n"
)


@pytest.mark.parametrize(
    ("held", "asked", "needle"), [("out", "out/sub", "lies inside"), ("out/sub", "out", "holds")]
)
def test_a_run_in_a_folder_above_or_below_another_runs_is_refused(tmp_path, held, asked, needle):
    """The lock covers the folder's tree: a second run may not write into a folder that
    lies inside another run's, nor into one that holds another run's folder. The holder
    is a separate process; the refused run names the other run's folder."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(tmp_path / held)],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        res = _run(["part-info", XIONG, "-o", tmp_path / asked])
        line = _one_error_line(res, needle, "another robomill run")
        assert str(tmp_path / held) in line
        assert not (tmp_path / asked / "xiong2020-blade").exists()
        # A sibling of the held folder is free.
        assert _run(["part-info", XIONG, "-o", tmp_path / "other"]).exit_code == 0
    finally:
        proc.communicate("", timeout=30)
    assert proc.returncode == 0
    assert _run(["part-info", XIONG, "-o", tmp_path / asked]).exit_code == 0  # released


def test_two_guards_of_one_process_on_nested_folders_share_the_run(tmp_path):
    """Nested guards of one run (a command and its per-part folders) take no second lock."""
    with OutputFolder(tmp_path / "out"), OutputFolder(tmp_path / "out" / "part"):
        atomic.write_text(tmp_path / "out" / "part" / "a.txt", "a\n")
    assert (tmp_path / "out" / "part" / "a.txt").read_text() == "a\n"


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_output_files_follow_the_umask(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        res = _run(["part-info", XIONG, "-o", tmp_path / "out"])
    finally:
        os.umask(old)
    assert res.exit_code == 0, res.output
    written = list((tmp_path / "out" / "xiong2020-blade").iterdir())
    assert written and all(stat.S_IMODE(p.stat().st_mode) == mode for p in written)


def test_a_part_name_is_printable_and_dumped_as_valid_toml(tmp_path):
    import tomllib

    from cam.part import dump_surface, load_part

    part = load_part(_renamed_part(tmp_path, 'x\x07y\x1bz\n"q\\'))
    assert part.name == 'x\\x07y\\x1bz\\n"q\\'  # escapes, never a raw control character
    text = dump_surface(part.surface, part.name + "\x7f", 'say "hi"\n')
    data = tomllib.loads(text)
    assert data["name"] == part.name + "\x7f" and data["description"] == 'say "hi"\n'
