"""robomill geometry kernel and CAM: B-splines, ruled surfaces, signed distances and their
derivatives, SE(3) helpers, part files."""

from cam.bspline import BSplineCurve, BSplineSurface
from cam.distance import FootPoints, control_point_jacobian, rigid_motion_jacobian, signed_distance
from cam.errors import InputFileError
from cam.outdir import OutputFolder, safe_name
from cam.part import Part, load_part
from cam.ruled import RuledSurface, RuledSurfaceFacts, ruled_surface_facts
from cam.surface import Surface, SurfaceDerivatives, Tessellation, surface_area, tessellate

__all__ = [
    "BSplineCurve",
    "BSplineSurface",
    "FootPoints",
    "InputFileError",
    "OutputFolder",
    "Part",
    "RuledSurface",
    "RuledSurfaceFacts",
    "Surface",
    "SurfaceDerivatives",
    "Tessellation",
    "control_point_jacobian",
    "load_part",
    "rigid_motion_jacobian",
    "ruled_surface_facts",
    "safe_name",
    "signed_distance",
    "surface_area",
    "tessellate",
]
