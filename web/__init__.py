"""robomill's browser UI (viser): ``robomill ui``.

- :mod:`web.state`: the application state and actions (no viser), driven by the tests;
- :mod:`web.scene`: the 3-D scene (part, maps, tool path, robot, frames);
- :mod:`web.panels`: the GUI panels; :mod:`web.plots`: their plotly figures;
- :mod:`web.colors`: the diverging error colours and the colour bar;
- :mod:`web.app`: the server over a workspace; :mod:`web.cli`: the command.

Nothing is imported here, so ``robomill`` starts without viser.
"""

__all__: list[str] = []
