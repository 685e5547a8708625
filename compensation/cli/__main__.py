"""``python -m compensation.cli``: the ``robomill`` command."""

from compensation.cli import main

main(prog_name="robomill")
