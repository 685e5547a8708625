"""``robomill ui``: the browser UI from the command line."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import click

from compensation.cli.options import (
    Quantity,
    cell_option,
    file_option,
    model_option,
    out_option,
    part_option,
    setting,
    world_option,
)

__all__ = ["ui"]


def _host(ctx, param, value: str) -> str:
    """The --host value once it resolves to an address of this machine (a server bound to
    anything else would never answer); click.BadParameter otherwise, at once."""
    import socket

    try:
        info = socket.getaddrinfo(value, None, type=socket.SOCK_STREAM)[0]
        family, kind, proto, _name, addr = info
        with socket.socket(family, kind, proto) as s:
            s.bind((addr[0], 0))
    except (OSError, UnicodeError) as exc:  # gaierror: not resolvable; errno 99: not ours
        why = getattr(exc, "strerror", None) or str(exc)
        raise click.BadParameter(
            f"{value!r} is not an interface of this machine ({why}); e.g. 127.0.0.1 or 0.0.0.0"
        ) from None
    return value


@click.command("ui")
@part_option("Part file (default: the bundled sample).", "part", default=None)
@cell_option("Cell file (default: kr210-flank).", "cell", default=None)
@file_option(
    "--points",
    default=None,
    help="Measured point file (default: simulate one cut in the world and measure it).",
)
@model_option("Model file of the diagnosis.", "model", default=None)
@world_option("World file to simulate (default: default.toml).", "world")
@setting(
    "--host",
    default="127.0.0.1",
    callback=_host,
    help="Interface to bind; 0.0.0.0 opens the page to the network.",
)
@setting(
    "--port",
    type=Quantity("", 0, 65535, integer=True),
    default=8080,
    help="Port (0: any free one; a busy one moves to the next free port, and says so).",
)
@click.option(
    "--data-dir",
    "data_dirs",
    multiple=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Folder whose files the page offers (repeatable; default: samples/).",
)
@out_option(Path("out"), "Output folder: simulated points and exports (also offered in the page).")
def ui(part, cell, points, model, world, host, port, data_dirs, out_dir) -> None:
    """Open the browser UI: the part, its measured errors, the model's diagnosis and the
    compensation loop, in a page served on HOST:PORT."""
    from web.app import start_ui

    for p in (part, cell, points, model, world):
        if p is not None and not p.is_file():
            from cam.errors import InputFileError

            raise InputFileError(p, "", "file not found")
    app = start_ui(
        part=part,
        cell=cell,
        points=points,
        model=model,
        world=world,
        host=host,
        port=port,
        data_dirs=data_dirs,
        out_dir=out_dir,
    )

    def stop(signum, frame):
        raise SystemExit(0)

    # A service manager's stop closes the port cleanly; installed before the URL is
    # printed, since whoever reads it may stop the server at once.
    signal.signal(signal.SIGTERM, stop)
    if port and app.port != port:
        click.echo(f"robomill ui: port {port} is busy; serving on port {app.port} instead")
    click.echo(f"robomill ui: {app.url}  (Ctrl+C stops it)")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
