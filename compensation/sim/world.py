"""Simulated worlds: ``world.toml`` (schema ``robomill-world`` v1) and what it holds.

A world is a list of physical effects with their true parameter values (some of them
hidden from the user's model), one master seed for everything random, a laser tracker pose
and a probing plan. Units: mm, s. Why a world is built this way: docs/methods/worlds.md.
"""

from __future__ import annotations

import copy
import inspect
from dataclasses import dataclass, replace
from pathlib import Path

from scipy.spatial.transform import Rotation

from cam import se3
from cam.errors import InputFileError, check_header, line_of_key, read_toml
from cam.part import Part
from compensation.effects import EFFECTS, Effect
from metrology.tracker import Tracker
from robotprog.cell import read_pose

__all__ = ["WORLD_SCHEMA", "World", "WorldEffect", "load_world", "reseeded"]

WORLD_SCHEMA = "robomill-world"
_BY_NAME = {cls.__name__: cls for cls in EFFECTS}


@dataclass(frozen=True)
class WorldEffect:
    effect: Effect
    hidden: bool


@dataclass(frozen=True, eq=False)
class World:
    """effects (in order), seed, tracker, probing plan (n_u, n_v), datum points per plane,
    and the dexel grid of the cut simulation."""

    name: str
    effects: tuple[WorldEffect, ...]
    seed: int
    tracker: Tracker
    plan: tuple[int, int]
    datum_points: int
    dexels: tuple[int, int]
    path: Path | None = None


def _effect(path: Path, text: str, index: int, table: dict, seed: int, part: Part) -> WorldEffect:
    kind = table.get("type")
    if kind not in _BY_NAME:
        raise InputFileError(
            path,
            f"effect[{index}].type",
            f"must be one of {', '.join(sorted(_BY_NAME))}; got {kind!r}",
            line_of_key(text, "effect", "type", index),
        )
    cls = _BY_NAME[kind]
    kwargs = {k: v for k, v in table.items() if k not in ("type", "hidden")}
    if "seed" in inspect.signature(cls.__init__).parameters and "seed" not in kwargs:
        kwargs["seed"] = seed * 1000 + index  # a stream of its own for every random effect
    try:
        eff = (
            cls.from_material(part.material, **kwargs)
            if kind == "CuttingForce" and not set(kwargs) & {p.name for p in cls.params}
            else cls(**kwargs)
        )
    except TypeError as exc:
        raise InputFileError(
            path, f"effect[{index}]", str(exc), line_of_key(text, "effect", None, index)
        ) from None
    for p in cls.params:
        v = eff.values.get(p.name, p.default)
        if not p.bounds[0] <= v <= p.bounds[1]:
            raise InputFileError(
                path,
                f"effect[{index}].{p.name}",
                f"{v} {p.unit} is outside [{p.bounds[0]}, {p.bounds[1]}]",
                line_of_key(text, "effect", p.name, index),
            )
    return WorldEffect(eff, bool(table.get("hidden", False)))


def load_world(path: str | Path, part: Part) -> World:
    """Read a world file for ``part`` (a CuttingForce without coefficients takes the part
    file's material). InputFileError names the file, line and field of any problem."""
    path = Path(path)
    text, data = read_toml(path)
    allowed = {"format", "version", "name", "description", "seed", "effect", "tracker", "sampling"}
    check_header(path, text, data, WORLD_SCHEMA, allowed)
    seed = data.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise InputFileError(
            path,
            "seed",
            "needs a whole number >= 0 (seeds all noise)",
            line_of_key(text, "", "seed"),
        )
    effects = tuple(
        _effect(path, text, i, t, seed, part) for i, t in enumerate(data.get("effect", []))
    )
    extras = ("outlier_rate", "probe_radius", "probe_accuracy", "dt")
    tr = data.get("tracker")
    T = (
        read_pose(path, text, data, "tracker", extras)
        if tr is not None
        else se3.from_rotation_translation(
            Rotation.from_euler("z", 135, degrees=True).as_matrix(), [2500.0, -1500.0, 400.0]
        )
    )
    extra = {k: float(tr[k]) for k in extras if tr and k in tr}
    s = data.get("sampling", {})
    return World(
        name=str(data.get("name", path.stem)),
        effects=effects,
        seed=seed,
        tracker=Tracker(T, **extra),
        plan=(int(s.get("n_u", 25)), int(s.get("n_v", 7))),
        datum_points=int(s.get("datum_points", 6)),
        dexels=(int(s.get("dexels_u", 200)), int(s.get("dexels_v", 30))),
        path=path,
    )


def reseeded(world: World, seed: int) -> World:
    """The same world with another master seed: the tracker noise and every random
    effect's stream change (as ``load_world`` derives them), the rest stays."""
    effects = []
    for i, w in enumerate(world.effects):
        eff = w.effect
        if hasattr(eff, "seed"):
            eff = copy.copy(eff)
            eff.seed = seed * 1000 + i
        effects.append(WorldEffect(eff, w.hidden))
    return replace(world, seed=seed, effects=tuple(effects))
