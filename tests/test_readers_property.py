"""Property tests of every reader of user files: on a truncated file, random bytes, random
byte changes or a random value in one field, a reader returns its object or raises
:class:`cam.errors.InputFileError`, never another exception (hypothesis, derandomised)."""

from __future__ import annotations

import atexit
import functools
import re
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cam.errors import InputFileError

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
SEED = ROOT / "tests" / "corpus" / "seed"
WORK = Path(tempfile.mkdtemp(prefix="robomill-readers-"))  # one folder for all examples
atexit.register(shutil.rmtree, WORK, ignore_errors=True)
shutil.copytree(SAMPLES / "robots", WORK / "robots")
(WORK / "cells").mkdir()
(WORK / "files").mkdir()

EXAMPLES = 20
SETTINGS = settings(
    derandomize=True,
    deadline=None,
    max_examples=EXAMPLES,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)


@functools.cache
def _part():
    from cam.part import load_part

    return load_part(SAMPLES / "xiong2020-blade" / "part.toml")


def _read_world(path):
    from compensation.sim.world import load_world

    return load_world(path, _part())


def _read_points(path):
    from metrology.points import read_points

    return read_points(path)


def _load_points(path):
    from metrology.importers import load_points

    return load_points(path, datums=["A", "B", "C"], min_surface=6, min_datum=3)


def _load_export(path):
    from metrology.importers import load_points

    return load_points(path, probe_radius=3.0)


def _reader(module: str, name: str):
    def read(path):
        import importlib

        return getattr(importlib.import_module(module), name)(path)

    return read


def _export_text() -> str:
    rows = [ln.split(",") for ln in (SEED / "xiong-points.csv").read_text().splitlines()[5:60]]
    return "Point;Feature;X [mm];Y [mm];Z [mm]\n" + "".join(
        f"{r[0]};{r[1]};{r[2]};{r[3]};{r[4]}\n" for r in rows
    )


# reader name -> (function of a path, the valid text it starts from, file name, folder)
READERS = {
    "part": (
        _reader("cam.part", "load_part"),
        (SAMPLES / "xiong2020-blade" / "part.toml").read_text(),
        "part.toml",
        "files",
    ),
    "cell": (
        _reader("robotprog.cell", "load_cell"),
        (SAMPLES / "cells" / "kr210-flank.toml").read_text(),
        "cell.toml",
        "cells",
    ),
    "robot-urdf": (
        _reader("robotprog.robot", "load_robot"),
        (SAMPLES / "robots" / "kuka-kr210-r3100-2.toml").read_text(),
        "robot.toml",
        "robots",
    ),
    "robot-mdh": (
        _reader("robotprog.robot", "load_robot"),
        (SAMPLES / "robots" / "kuka-kr6-2.toml").read_text(),
        "robot.toml",
        "robots",
    ),
    "world": (
        _read_world,
        (SAMPLES / "worlds" / "default.toml").read_text(),
        "world.toml",
        "files",
    ),
    "model": (
        _reader("compensation.model", "load_model"),
        (SAMPLES / "models" / "complete.toml").read_text(),
        "model.toml",
        "files",
    ),
    "cl": (_reader("cam.cl", "read_cl"), (SEED / "xiong-cl.csv").read_text(), "cl.csv", "files"),
    "points": (_read_points, (SEED / "xiong-points.csv").read_text(), "points.csv", "files"),
    "points-import": (_load_points, (SEED / "xiong-points.csv").read_text(), "pts.csv", "files"),
    "points-export": (_load_export, _export_text(), "export.csv", "files"),
}
# (test, reader) pairs that fail today, with the owner of the fix: strict xfails, so a
# fixed reader turns red here until its line is removed. The lead empties this list.
KNOWN_FAILING: dict[tuple[str, str], str] = {}


def readers(test: str) -> list:
    """The readers as parameters of ``test``, the known failures marked."""
    return [
        pytest.param(
            name,
            marks=[pytest.mark.xfail(strict=True, reason=KNOWN_FAILING[test, name])]
            if (test, name) in KNOWN_FAILING
            else [],
        )
        for name in READERS
    ]


NUMBER = re.compile(rb"(?<![A-Za-z_\d.])-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def check(name: str, data: bytes) -> None:
    """The reader on ``data`` returns or raises InputFileError; anything else fails."""
    read, _text, file, folder = READERS[name]
    path = WORK / folder / file
    path.write_bytes(data)
    try:
        read(path)
    except InputFileError:
        pass


odd_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(lambda x: repr(x).encode()),
    st.integers(min_value=-(10**30), max_value=10**30).map(lambda x: str(x).encode()),
    st.sampled_from(
        [
            b"nan",
            b"inf",
            b"-inf",
            b"0",
            b"-0",
            b"-1",
            b"1e308",
            b"1e-308",
            b"1e400",
            b'"x"',
            b"true",
            b"[]",
            b"",
            b"0x10",
            b"1_000",
            b"2.5",
            b"NaN",
            b"+inf",
        ]
    ),
)


@pytest.mark.parametrize("name", readers("truncated"))
@SETTINGS
@given(frac=st.floats(0, 1))
def test_truncated_file_is_read_or_refused(name, frac):
    data = READERS[name][1].encode()
    check(name, data[: int(len(data) * frac)])


@pytest.mark.parametrize("name", readers("bytes"))
@SETTINGS
@given(data=st.binary(max_size=400))
def test_random_bytes_are_refused_or_read(name, data):
    check(name, data)


@pytest.mark.parametrize("name", readers("changes"))
@SETTINGS
@given(
    changes=st.lists(
        st.tuples(st.floats(0, 1, exclude_max=True), st.binary(min_size=1, max_size=3)),
        min_size=1,
        max_size=4,
    )
)
def test_random_byte_changes_are_refused_or_read(name, changes):
    data = bytearray(READERS[name][1].encode())
    for where, new in changes:
        i = int(where * len(data))
        data[i : i + len(new)] = new
    check(name, bytes(data))


@pytest.mark.parametrize("name", readers("number"))
@SETTINGS
@given(which=st.floats(0, 1, exclude_max=True), value=odd_values)
def test_random_number_in_a_field_is_refused_or_read(name, which, value):
    data = READERS[name][1].encode()
    # the numbers robomill reads: outside TOML comments (a points file's "# key:" lines count)
    toml = READERS[name][2].endswith(".toml")
    spans = [
        m.span()
        for m in NUMBER.finditer(data)
        if not toml or b"#" not in data[data.rfind(b"\n", 0, m.start()) + 1 : m.start()]
    ]
    start, end = spans[int(which * len(spans))]
    check(name, data[:start] + value + data[end:])
