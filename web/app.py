"""robomill's browser UI: a viser server over a :class:`web.state.Workspace`.

:func:`start_ui` builds the workspace from the files given (by default the bundled
xiong2020-blade sample in the kr210-flank cell and the default world, whose cut is
simulated and measured in the background, so the page is usable at once and shows the
progress), starts the server bound to 127.0.0.1 and returns the :class:`RobomillUI`.
viser's client ships inside its wheel, so the page needs no network. GUI elements and
scene nodes are the server's, shared by every browser tab.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

from web.panels import Panels
from web.scene import SceneView
from web.state import Workspace

__all__ = ["ROOT", "SAMPLES", "RobomillUI", "default_files", "start_ui"]

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"


def default_files() -> dict[str, Path | None]:
    """The bundled sample: xiong2020-blade, the kr210-flank cell, the default world (its
    cut simulated and measured), and the sample model (nominal.toml, else the first one)
    if there is one."""
    models = sorted((SAMPLES / "models").glob("*.toml"))
    # What a user believes of the default world, when that sample is there.
    models.sort(key=lambda p: p.stem != "nominal")
    return {
        "part": SAMPLES / "xiong2020-blade" / "part.toml",
        "cell": SAMPLES / "cells" / "kr210-flank.toml",
        "points": None,
        "model": models[0] if models else None,
        "world": SAMPLES / "worlds" / "default.toml",
    }


class RobomillUI:
    """A running UI: ``server`` (viser), ``workspace``, ``view`` (the scene), ``panels``.
    ``host`` defaults to 127.0.0.1 (viser's own default is every interface); port 0 picks
    a free one, a busy port moves to the next free one."""

    def __init__(self, workspace: Workspace, *, host: str = "127.0.0.1", port: int = 8080) -> None:
        import viser

        self.workspace = workspace
        # No panel label: the title bar then says "Connected" once the page is live.
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        scene = self.server.scene
        # The default environment map makes the first lit frame take seconds in software
        # rendering (and early clicks are lost); plain lights instead.
        scene.configure_environment_map(hdri=None)
        scene.configure_default_lights(True, cast_shadow=False)
        scene.set_up_direction("+z")
        scene.add_light_ambient("/lights/ambient", intensity=0.9)
        scene.add_light_directional("/lights/sun", intensity=1.6, position=(2.0, -3.0, 5.0))
        self.server.gui.configure_theme(
            control_width="large", show_share_button=False, show_logo=False
        )
        self.view = SceneView(scene, workspace)
        self.view.add_floor()
        self.panels = Panels(self.server, workspace, self.view)
        self.server.initial_camera.near = 0.002
        self.server.initial_camera.far = 100.0
        workspace.subscribe(self._changed)
        self._first_view = True
        self.connected = threading.Event()  # set when the first browser tab connects
        self.server.on_client_connect(lambda _client: self.connected.set())

    def _changed(self, topics: frozenset[str]) -> None:
        self.view.render(topics)
        self.panels.update(topics)
        ws = self.workspace
        if self._first_view and ws.part is not None and ws.cell is not None:
            self._first_view = False
            pos, look = self.view.part_view()
            self.server.initial_camera.position = pos
            self.server.initial_camera.look_at = look
            self.panels.set_camera("Part")

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}/"

    def stop(self) -> None:
        """Stop the timeline, the worker thread and the server (the port is released)."""
        self.panels.stop_playing()
        self.workspace.close()
        self.server.stop()


def start_ui(
    *,
    part: Path | None = None,
    cell: Path | None = None,
    points: Path | None = None,
    model: Path | None = None,
    world: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    data_dirs: Sequence[Path] = (),
    out_dir: Path = Path("out"),
    sample: bool = True,
    diagnosis=None,
    tolerance: float = 0.05,
    wait: float = 3.0,
) -> RobomillUI:
    """Start the UI and load the given files in the background (see the module docstring).
    With ``sample`` the files left out come from :func:`default_files`; ``data_dirs``
    default to the repository's samples/ (the output folder is always listed).
    ``diagnosis`` replaces the ``compensation.diagnose`` backend (tests). The loading
    starts when the first page has connected, or after ``wait`` s."""
    ws = Workspace(list(data_dirs) or [SAMPLES], out_dir, diagnosis=diagnosis, tolerance=tolerance)
    given = {"part": part, "cell": cell, "points": points, "model": model, "world": world}
    if sample:
        defaults = default_files()
        if points is not None:
            defaults["world"] = None  # measured points given: nothing to simulate
        given = {k: v if v is not None else defaults[k] for k, v in given.items()}
    ui = RobomillUI(ws, host=host, port=port)
    names = {k: ws.allow(k, v) for k, v in given.items() if v is not None}

    def load() -> None:
        # The first page to open gets the machine for its start (a second or two in
        # software rendering); the load follows at once, or after ``wait`` s anyway.
        if ui.connected.wait(wait):
            time.sleep(0.5)
        ws.submit("load", **names)

    ws.say("starting: the files load once the page is open")
    threading.Thread(target=load, name="robomill-ui-start", daemon=True).start()
    return ui
