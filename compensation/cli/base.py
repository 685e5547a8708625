"""The machinery under the ``robomill`` commands: the lazy command group, the one-line
input error and how paths are shown. Imports click and the standard library only, so that
``robomill --help`` starts at once."""

from __future__ import annotations

import functools
import importlib
import os
import sys
from gettext import gettext

import click

__all__ = ["LazyGroup", "UserError", "guard_outputs", "shown"]


class UserError(click.ClickException):
    """Bad input: one line on stderr, exit status 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"robomill: error: {self.message}", err=True)


class LazyGroup(click.Group):
    """A group whose commands are imported by name when one is called (click's lazy group).

    ``lazy_commands`` maps a command name to ``("module:attr", help)``; ``help`` is the first
    paragraph of the command's help, so that the group's ``--help`` lists the commands
    without importing them. An :class:`cam.errors.InputFileError` raised by a command ends
    as a :class:`UserError`.
    """

    def __init__(self, *args, lazy_commands: dict[str, tuple[str, str]] | None = None, **kw):
        super().__init__(*args, **kw)
        self.lazy_commands = dict(lazy_commands or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy_commands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in self.lazy_commands:
            module, _sep, attr = self.lazy_commands[cmd_name][0].partition(":")
            self.add_command(getattr(importlib.import_module(module), attr), cmd_name)
        cmd = super().get_command(ctx, cmd_name)
        return None if cmd is None else guard_outputs(cmd)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The command list as :meth:`click.Group.format_commands` writes it, from the
        registry's help for the commands not imported yet."""
        commands = []
        for name in self.list_commands(ctx):
            cmd = self.commands.get(name) or click.Command(name, help=self.lazy_commands[name][1])
            if not cmd.hidden:
                commands.append((name, cmd))
        if commands:
            limit = formatter.width - 6 - max(len(name) for name, _cmd in commands)
            rows = [(name, cmd.get_short_help_str(limit)) for name, cmd in commands]
            with formatter.section(gettext("Commands")):  # translated as click does
                formatter.write_dl(rows)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except Exception as exc:
            model = sys.modules.get("compensation.model")  # a plugin's code raised (or under)
            said = model.plugin_error(exc) if model is not None else None
            if said is not None:
                raise UserError(said) from None
            errors = sys.modules.get("cam.errors")  # not imported: nothing raised its error
            if errors is not None and isinstance(exc, errors.InputFileError):
                raise UserError(str(exc)) from None
            raise
        except KeyboardInterrupt as exc:
            # compensation.interrupts.Interrupted (SIGINT / SIGTERM): one line, 130 / 143
            status = getattr(exc, "exit_status", None)
            if status is None:
                raise
            click.echo(f"robomill: {exc}", err=True)
            ctx.exit(status)


def _is_file_param(param: click.Parameter) -> bool:
    t = param.type
    return isinstance(t, click.Path) and t.file_okay and not t.dir_okay


def guard_outputs(cmd: click.Command) -> click.Command:
    """Run ``cmd`` (once wrapped, in place) inside a :class:`cam.outdir.OutputFolder` on its
    ``out_dir`` parameter when it has one and it is given: everything the command writes
    lies under that folder, never replaces one of its input files (its file parameters,
    and the existing files among its variadic arguments) or a file robomill did not write;
    a refusal is one line, exit status 2."""
    names = {p.name for p in cmd.params}
    if "out_dir" not in names or getattr(cmd.callback, "robomill_guarded", False):
        return cmd
    files = [p.name for p in cmd.params if _is_file_param(p)]
    variadic = [p.name for p in cmd.params if p.nargs == -1 and not _is_file_param(p)]
    inner = cmd.callback

    @functools.wraps(inner)
    def callback(*args, **kw):
        if kw.get("out_dir") is None:
            return inner(*args, **kw)
        from cam.outdir import OutputFolder

        inputs = []
        for name in files + variadic:
            value = kw.get(name)
            for v in value if isinstance(value, (tuple, list)) else (value,):
                if v is not None and (name in files or os.path.isfile(v)):
                    inputs.append(v)
        with OutputFolder(kw["out_dir"], inputs=inputs, command=cmd.name or ""):
            return inner(*args, **kw)

    callback.robomill_guarded = True
    cmd.callback = callback
    return cmd


def shown(path) -> str:
    """A path as the user would type it: relative to the working folder when inside it
    ("-" for None)."""
    if path is None:
        return "-"
    path = str(path)
    rel = os.path.relpath(path)
    return path if rel.startswith("..") else rel
