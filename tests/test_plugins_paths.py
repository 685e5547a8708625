"""Plugins and paths inside files: a plugin that fails is one line naming its file (and
class), a malformed ``[plugins]`` is an input error with its line, a plugin may not replace
a library effect, and paths that leave their file's folder are noted once."""

from __future__ import annotations

import re
import shutil
import textwrap

import click
import pytest
from click.testing import CliRunner

from cam import paths
from cam.errors import InputFileError
from compensation.cli import main
from compensation.cli.base import LazyGroup
from compensation.model import load_model, plugin_error
from robotprog.cell import load_cell
from robotprog.robot import load_robot
from tests.conftest import CELL, ROOT

PART = ROOT / "samples" / "xiong2020-blade" / "part.toml"
ROBOTS = ROOT / "samples" / "robots"

EFFECT = textwrap.dedent(
    '''
    from compensation.effects import Effect, Param


    class {name}(Effect):
        """A test effect whose design matrix {body}."""

        stage = "tool_geometry"
        params = (Param("step", "mm", 0.0, (-0.2, 0.2)),)
        linear = True

        def design_matrix(self, ctx, theta=None):
            {code}

        def deviation(self, ctx, theta):
            return self.design_matrix(ctx)[:, 0] * float(theta[0])
    '''
)


def _effect(name="RadiusStep", code="return ctx", body="returns its context") -> str:
    return EFFECT.format(name=name, code=code, body=body)


def _model(folder, plugins: str, name="model.toml"):
    """A model file in ``folder`` with the ``plugins`` text (a TOML fragment) after its
    header."""
    path = folder / name
    path.write_text(
        'format = "robomill-model"\nversion = 1\nname = "t"\n'
        f'{plugins}\n\n[[effect]]\ntype = "CuttingForce"\n'
    )
    return path


@pytest.fixture
def notes():
    """The notes said during the test (cam.paths.note), in order."""
    said: list[str] = []
    old = paths.set_note_sink(said.append)
    yield said
    paths.set_note_sink(old)


def _error_line(path, line: int, field: str, text: str) -> str:
    return f"{path}:{line}: {field}: {text}"


def test_a_plugin_that_raises_on_import_is_one_line_naming_it(tmp_path):
    (tmp_path / "fx.py").write_text("import math\n\nraise RuntimeError('no licence\\nhere')\n")
    model = _model(tmp_path, '[plugins]\npaths = ["fx.py"]')
    with pytest.raises(InputFileError) as err:
        load_model(model)
    msg = str(err.value)
    assert msg.startswith(f"{model}:5: plugins.paths: ")
    assert "fx.py: importing it raised RuntimeError: no licence here (line 3)" in msg
    assert "\n" not in msg
    # Through the CLI: the model is read before any work, one line, exit status 2.
    points = tmp_path / "points.csv"
    points.write_text("")
    res = CliRunner().invoke(
        main,
        ["diagnose", str(points), "--part", str(PART), "--cell", str(CELL), "--model", str(model)],
    )
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("robomill:")]
    assert lines == [f"robomill: error: {msg}"]
    assert "Traceback" not in res.output


def test_a_plugin_with_a_syntax_error_names_its_line(tmp_path):
    (tmp_path / "fx.py").write_text("x = 1\ndef broken(:\n")
    with pytest.raises(
        InputFileError, match=r"fx\.py: importing it raised SyntaxError.*\(line 2\)"
    ):
        load_model(_model(tmp_path, '[plugins]\npaths = ["fx.py"]'))


def test_a_plugin_that_raises_in_its_effect_is_one_line_naming_file_and_class(tmp_path):
    (tmp_path / "fx.py").write_text(_effect("Broken", "return 1 / 0", "divides by zero"))
    model = load_model(_model(tmp_path, '[plugins]\npaths = ["fx.py"]'))
    effect = model.effect_class("Broken")(step=0.01)
    with pytest.raises(ZeroDivisionError) as err:
        effect.deviation(None, [0.01])
    line = 1 + (tmp_path / "fx.py").read_text().splitlines().index("        return 1 / 0")
    expected = (
        f"plugin {tmp_path / 'fx.py'}: Broken.design_matrix raised ZeroDivisionError: "
        f"division by zero (line {line})"
    )
    assert plugin_error(err.value) == expected
    # ... also when library code wrapped it in an error of its own (the diagnosis turns a
    # ValueError into an error on the points file):
    try:
        try:
            effect.deviation(None, [0.01])
        except ZeroDivisionError as exc:
            raise InputFileError("points.csv", "", str(exc)) from None
    except InputFileError as wrapped:
        assert plugin_error(wrapped) == expected
    assert plugin_error(ValueError("not from a plugin")) is None

    # The CLI's group prints it as one line with exit status 2, not a traceback.
    @click.command()
    def run():
        effect.deviation(None, [0.01])

    group = LazyGroup(commands={"run": run})
    res = CliRunner().invoke(group, ["run"])
    assert res.exit_code == 2 and res.output == f"robomill: error: {expected}\n"


@pytest.mark.parametrize(
    "fragment, line, field, needle",
    [
        ('plugins = "fx.py"', 4, "plugins", "needs a table"),
        ("plugins = 3", 4, "plugins", "needs a table"),
        ("[plugins]\npaths = 3", 5, "plugins.paths", "needs a list of file names"),
        ('[plugins]\npaths = "fx.py"', 5, "plugins.paths", "needs a list of file names"),
        ('[plugins]\npaths = ["fx.py", 2]', 5, "plugins.paths", "needs a list of file names"),
        ('[plugins]\npath = ["fx.py"]', 5, "plugins.path", "unknown key (allowed: paths)"),
        ('[plugins]\npaths = ["missing.py"]', 5, "plugins.paths", "missing.py: cannot import"),
    ],
)
def test_malformed_plugins_are_input_errors_with_their_line(
    tmp_path, fragment, line, field, needle
):
    (tmp_path / "fx.py").write_text(_effect())
    model = _model(tmp_path, fragment)
    with pytest.raises(InputFileError) as err:
        load_model(model)
    assert str(err.value).startswith(f"{model}:{line}: {field}: ")
    assert needle in str(err.value)


def test_a_plugin_may_not_replace_a_library_effect(tmp_path):
    (tmp_path / "fx.py").write_text(_effect("ToolBending"))
    model = _model(tmp_path, '[plugins]\npaths = ["fx.py"]')
    with pytest.raises(InputFileError) as err:
        load_model(model)
    assert str(err.value) == _error_line(
        model,
        5,
        "plugins.paths",
        f"{tmp_path / 'fx.py'}: class ToolBending has the name of an effect of the library; "
        "a user effect may not replace another: rename it",
    )


def test_two_plugins_may_not_define_the_same_effect(tmp_path):
    (tmp_path / "a.py").write_text(_effect())
    (tmp_path / "b.py").write_text(_effect())
    with pytest.raises(InputFileError, match=r"b\.py: class RadiusStep has the name of an effect"):
        load_model(_model(tmp_path, '[plugins]\npaths = ["a.py", "b.py"]'))


def test_plugin_paths_are_relative_to_the_model_file(tmp_path, monkeypatch, notes):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "fx.py").write_text(_effect())
    model = _model(tmp_path / "models", '[plugins]\npaths = ["fx.py"]')
    monkeypatch.chdir(tmp_path)  # not the model's folder
    assert "RadiusStep" in [c.__name__ for c in load_model(model).registry]
    assert notes == []


def test_a_plugin_outside_the_model_folder_is_noted_once(tmp_path, notes):
    (tmp_path / "fx.py").write_text(_effect())
    (tmp_path / "models").mkdir()
    model = _model(tmp_path / "models", '[plugins]\npaths = ["../fx.py"]')
    load_model(model)
    load_model(model)
    assert notes == [
        f"{model}:5: plugins.paths: '../fx.py' climbs out of the file's folder: using "
        f"{(tmp_path / 'fx.py').resolve()}"
    ]


def _cell_with_robot(folder, robot: str):
    text = CELL.read_text()
    assert 'robot = "../robots/kuka-kr210-r3100-2.toml"' in text
    path = folder / "cell.toml"
    path.write_text(text.replace('"../robots/kuka-kr210-r3100-2.toml"', f'"{robot}"'))
    return path


def test_a_cell_with_an_absolute_robot_path_is_noted_once(tmp_path, notes):
    robot = ROBOTS / "kuka-kr6-2.toml"  # an MDH robot: no URDF beside it needed
    shutil.copy(robot, tmp_path / "kr6.toml")
    cell = _cell_with_robot(tmp_path / "", str(tmp_path / "kr6.toml"))
    line = 1 + cell.read_text().splitlines().index(f'robot = "{tmp_path / "kr6.toml"}"')
    assert load_cell(cell).robot.name == load_robot(robot).name
    load_cell(cell)
    assert notes == [
        f"{cell}:{line}: robot: '{tmp_path / 'kr6.toml'}' is an absolute path: using "
        f"{(tmp_path / 'kr6.toml').resolve()}"
    ]


def test_a_cell_whose_robot_path_climbs_out_is_noted(tmp_path, notes):
    (tmp_path / "cells").mkdir()
    (tmp_path / "robots").mkdir()
    shutil.copy(ROBOTS / "kuka-kr6-2.toml", tmp_path / "robots" / "kr6.toml")
    cell = _cell_with_robot(tmp_path / "cells", "../robots/kr6.toml")
    load_cell(cell)
    assert len(notes) == 1 and "robot: '../robots/kr6.toml' climbs out of" in notes[0]


def test_a_robot_with_an_absolute_urdf_path_is_noted(tmp_path, notes):
    text = (ROBOTS / "kuka-kr210-r3100-2.toml").read_text()
    urdf = ROBOTS / "kuka-kr210-r3100-2.urdf"
    shutil.copy(urdf, tmp_path / "kr210.urdf")
    robot = tmp_path / "robot.toml"
    robot.write_text(
        text.replace('urdf = "kuka-kr210-r3100-2.urdf"', f'urdf = "{tmp_path / "kr210.urdf"}"')
    )
    load_robot(robot)
    assert len(notes) == 1 and re.match(
        rf"{re.escape(str(robot))}:\d+: urdf: '.*kr210\.urdf' is an absolute path", notes[0]
    )


@pytest.mark.parametrize("cell", sorted((ROOT / "samples" / "cells").glob("*.toml")))
def test_the_sample_cells_say_nothing(cell, notes):
    """The bundled cells name ``../robots/...``: inside robomill's samples, no note (the
    demo's output stays as it is)."""
    load_cell(cell)
    assert notes == []


def test_the_cli_prints_a_note_on_stderr(tmp_path):
    """The note reaches the user as ``robomill: note: ...`` once, beside the output."""
    shutil.copy(ROBOTS / "kuka-kr6-2.toml", tmp_path / "kr6.toml")
    cell = _cell_with_robot(tmp_path, str(tmp_path / "kr6.toml"))
    (tmp_path / "fx.py").write_text("raise ImportError('stop here')\n")
    model = _model(tmp_path, '[plugins]\npaths = ["fx.py"]')
    points = tmp_path / "points.csv"
    points.write_text("")
    res = CliRunner().invoke(
        main,
        ["diagnose", str(points), "--part", str(PART), "--cell", str(cell), "--model", str(model)],
    )
    said = [ln for ln in res.output.splitlines() if ln.startswith("robomill:")]
    assert res.exit_code == 2
    assert len(said) == 2 and said[0].startswith("robomill: note: ") and "robot:" in said[0]
    assert said[1].startswith("robomill: error: ") and "stop here" in said[1]


_WORDY = _effect("Wordy", "return __import__('numpy').ones((ctx.n, 1))") + (
    "\n    @staticmethod\n    def explain(values):\n        raise KeyError('amp')\n"
)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "text", "said"),
    [
        (
            "Broken",
            _effect("Broken", "return 1 / 0", "divides by zero"),
            "Broken.design_matrix raised ZeroDivisionError: division by zero (line ",
        ),
        ("Wordy", _WORDY, "Wordy.explain raised KeyError"),
    ],
    ids=["design_matrix", "explain"],
)
def test_a_plugin_raising_inside_the_diagnosis_is_one_line(default_cut, tmp_path, name, text, said):
    """End to end: the diagnosis evaluates the plugin's candidate (its design matrix, then
    the report's reading of it through its explain hook), which raises; the CLI prints one
    line naming the plugin file and the method, exit status 2."""
    from metrology.points import write_points

    (tmp_path / "fx.py").write_text(text)
    model = _model(tmp_path, '[plugins]\npaths = ["fx.py"]')
    points = write_points(tmp_path / "points.csv", default_cut("xiong2020-blade").points)
    args = ["diagnose", str(points), "--part", str(PART), "--cell", str(CELL)]
    args += ["--model", str(model), "--candidates", name, "--dexels", "40x8"]
    res = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "out")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert res.output.splitlines()[-1].startswith(
        f"robomill: error: plugin {tmp_path / 'fx.py'}: {said}"
    )


# --- plugins in world files ----------------------------------------------------------------


def _world_with_plugin(folder, effect_text: str) -> object:
    """The default world with ``[plugins] paths = ["fx.py"]`` and ``effect_text`` (a TOML
    fragment of [[effect]] tables) appended, written to ``folder``."""
    world = folder / "world.toml"
    base = (ROOT / "samples" / "worlds" / "default.toml").read_text()
    head, sep, rest = base.partition("\n[")  # [plugins] before the first table
    world.write_text(f'{head}\n[plugins]\npaths = ["fx.py"]\n{sep}{rest}\n{effect_text}')
    return world


def test_a_world_simulates_a_user_effect_from_its_plugins(tmp_path):
    """A user's effect named in a world file's [plugins], as in a model file: loaded,
    hidden as the file says, and simulated (a radius 0.05 mm larger cuts 0.05 mm deeper,
    against the same world without it); a plugin shadowing a library effect is refused
    with its line."""
    import dataclasses

    import numpy as np

    from cam.part import load_part
    from compensation.sim import load_world, simulate
    from robotprog.cell import load_cell

    code = "return np.ones((ctx.n, 1))"
    (tmp_path / "fx.py").write_text("import numpy as np\n" + _effect("RadiusStep", code))
    world_file = _world_with_plugin(
        tmp_path, '[[effect]]\ntype = "RadiusStep"\nstep = 0.05\nhidden = true\n'
    )
    part = load_part(ROOT / "samples" / "cylinder-section" / "part.toml")
    world = load_world(world_file, part)
    step = world.effects[-1]
    assert type(step.effect).__name__ == "RadiusStep" and step.hidden
    assert step.effect.values["step"] == 0.05
    cell = load_cell(CELL)
    without = dataclasses.replace(world, effects=world.effects[:-1])
    cut = simulate(part, cell, world).cut
    ref = simulate(part, cell, without).cut
    ok = cut.cut & ref.cut
    np.testing.assert_allclose(np.median(cut.error[ok] - ref.error[ok]), -0.05, atol=0.005)
    # The plugin may not replace a library effect, in a world file as in a model file.
    (tmp_path / "fx.py").write_text(_effect("ToolBending"))
    with pytest.raises(InputFileError, match=r"world\.toml:\d+: plugins\.paths: .*ToolBending"):
        load_world(world_file, part)
