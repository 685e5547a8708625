"""The robot program files robomill writes and how long programs are split, as plain
constants (no numerical imports: the CLI's options read them before any work)."""

__all__ = ["PROGRAM_CHUNK", "PROGRAM_FORMATS"]

PROGRAM_FORMATS = ("csv", "krl", "rapid")
# Points per KRL subprogram and per RAPID PROC: controllers load and scan long programs
# slowly and cap a module's size; 2000 motions stays well inside both.
PROGRAM_CHUNK = 2000
