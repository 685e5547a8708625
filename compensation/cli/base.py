"""The machinery under the ``robomill`` commands: the lazy command group, the one-line
input error and how paths are shown. Imports click and the standard library only, so that
``robomill --help`` starts at once."""

from __future__ import annotations

import importlib
import os
import sys
from gettext import gettext

import click

__all__ = ["LazyGroup", "UserError", "shown"]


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
        return super().get_command(ctx, cmd_name)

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
            errors = sys.modules.get("cam.errors")  # not imported: nothing raised its error
            if errors is not None and isinstance(exc, errors.InputFileError):
                raise UserError(str(exc)) from None
            raise


def shown(path) -> str:
    """A path as the user would type it: relative to the working folder when inside it
    ("-" for None)."""
    if path is None:
        return "-"
    path = str(path)
    rel = os.path.relpath(path)
    return path if rel.startswith("..") else rel
