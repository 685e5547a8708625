"""The simulated side: worlds (:mod:`.world`), machining and measuring a part in one
(:mod:`.cut`), the closed loop (:mod:`.loop`) with the non-repeatable floor (:mod:`.floor`),
the cut's noise (:mod:`.noise`), the frame-free tests (:mod:`.noise_tests`) and the rigid
filter (:mod:`.kalman`), and the offline ILC runs (:mod:`.ilc`) on the simulated cell
(:mod:`.ilc_plant`) with their identification experiments (:mod:`.ilc_ident`).

The effects a world holds are :mod:`compensation.effects`, shared with the models."""

from compensation.sim.cut import (
    Simulation,
    machine,
    simulate,
    write_simulation,
)
from compensation.sim.floor import (
    floor_of,
    frame_error_field,
    non_repeatable_floor,
    repeat_cuts,
)
from compensation.sim.ilc import (
    METHODS,
    ILCRun,
    corrected_program,
    run_method,
    write_ilc,
)
from compensation.sim.ilc_ident import (
    identify_armside,
    identify_compliance,
    identify_impulse_responses,
    identify_local_arx,
)
from compensation.sim.ilc_plant import (
    FORCE_SIGMA_N,
    ROTATION_LEVER_MM,
    ILCSetup,
    Measured,
    cartesian_correction,
    force_part_frame,
    ilc_setup,
    measure,
    rotation_log,
    sag_offset,
    tool_jacobians,
    tool_poses_at,
)
from compensation.sim.kalman import (
    GAIN_ERROR,
    RigidPrior,
    gain_scale,
    rigid_filter,
    rigid_signature,
)
from compensation.sim.loop import (
    FEATURE_POINTS,
    Iteration,
    LoopResult,
    closed_loop,
    write_loop,
)
from compensation.sim.noise import (
    SHARED_TAUS,
    CutNoise,
    noise_terms,
    repeat_scale,
    rigid_part,
    rigid_rows,
    shared_noise,
)
from compensation.sim.noise_tests import (
    frame_free_tests,
    systematic_z,
)
from compensation.sim.world import (
    WORLD_SCHEMA,
    World,
    WorldEffect,
    load_world,
    reseeded,
)

__all__ = [
    "FEATURE_POINTS",
    "FORCE_SIGMA_N",
    "GAIN_ERROR",
    "METHODS",
    "ROTATION_LEVER_MM",
    "SHARED_TAUS",
    "WORLD_SCHEMA",
    "CutNoise",
    "ILCRun",
    "ILCSetup",
    "Iteration",
    "LoopResult",
    "Measured",
    "RigidPrior",
    "Simulation",
    "World",
    "WorldEffect",
    "cartesian_correction",
    "closed_loop",
    "corrected_program",
    "floor_of",
    "force_part_frame",
    "frame_error_field",
    "frame_free_tests",
    "gain_scale",
    "identify_armside",
    "identify_compliance",
    "identify_impulse_responses",
    "identify_local_arx",
    "ilc_setup",
    "load_world",
    "machine",
    "measure",
    "noise_terms",
    "non_repeatable_floor",
    "repeat_cuts",
    "repeat_scale",
    "reseeded",
    "rigid_filter",
    "rigid_part",
    "rigid_rows",
    "rigid_signature",
    "rotation_log",
    "run_method",
    "sag_offset",
    "shared_noise",
    "simulate",
    "systematic_z",
    "tool_jacobians",
    "tool_poses_at",
    "write_ilc",
    "write_loop",
    "write_simulation",
]
