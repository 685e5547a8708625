"""robomill robot programs: robot models (Pinocchio), IK, RobotProgram, execution, exporters.

The public names live in the submodules, each with its ``__all__``: :mod:`~robotprog.cell`,
:mod:`~robotprog.robot`, :mod:`~robotprog.ik`, :mod:`~robotprog.program`,
:mod:`~robotprog.execution`, :mod:`~robotprog.dynamics`, :mod:`~robotprog.ident` and
:mod:`~robotprog.ilc` (packages), :mod:`~robotprog.tracking`, :mod:`~robotprog.export` and
:mod:`~robotprog.report`. None is re-exported here: their
names clash (``robotprog.ik.ik``, ``simulate`` in both ``dynamics`` and ``ident``), and
importing one submodule must not load Pinocchio for the others.
"""

__all__: list[str] = []
