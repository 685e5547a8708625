"""cam.memo: a memoised step computes once per distinct input and hands every caller its
own copy; the memoised pipeline steps give what the plain functions give, bit for bit."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np
import pytest

from cam.memo import memoized

ROOT = Path(__file__).resolve().parents[1]
XIONG = ROOT / "samples" / "xiong2020-blade" / "part.toml"


def _counted(**kw):
    calls = []

    @memoized(**kw)
    def f(x, scale=1.0):
        calls.append(1)
        if scale < 0:
            raise ValueError("negative scale")
        return {"y": np.asarray(x, float) * scale}

    return f, calls


def test_equal_inputs_compute_once_and_every_caller_gets_its_own_copy():
    f, calls = _counted()
    a = f(np.arange(3.0), scale=2.0)
    b = f(np.arange(3.0), scale=2.0)  # other objects, equal content
    assert len(calls) == 1 and np.array_equal(a["y"], b["y"]) and a["y"] is not b["y"]
    a["y"][:] = -1  # a caller changing its result changes nothing for the next
    b["y"][:] = -2
    assert np.array_equal(f(np.arange(3.0), scale=2.0)["y"], [0.0, 2.0, 4.0])
    f(np.arange(3.0), scale=3.0)
    f(np.arange(4.0), scale=2.0)
    assert len(calls) == 3


def test_exceptions_and_unpicklable_arguments_are_computed_every_time():
    f, calls = _counted()
    for _ in range(2):
        with pytest.raises(ValueError, match="negative scale"):
            f(np.ones(2), scale=-1.0)
    assert len(calls) == 2

    @memoized()
    def g(fn):
        calls.append(1)
        return fn(1)

    assert g(lambda x: x + 1) == 2 and g(lambda x: x + 1) == 2
    assert len(calls) == 4


class Lazy:
    def __init__(self, x):
        self.x = np.asarray(x, float)

    @functools.cached_property
    def doubled(self):
        return 2 * self.x


def test_an_object_used_in_between_gives_the_same_key():
    """What a cached property holds is derived: an argument whose cache was filled after
    the first call is still the same argument (a used robot, a B-spline's basis)."""
    calls = []

    @memoized()
    def f(obj):
        calls.append(1)
        return obj.doubled.sum()  # fills the cache of the caller's object

    a = Lazy([1.0, 2.0])
    assert f(a) == 6.0 and "doubled" in vars(a)
    assert f(a) == 6.0 and f(Lazy([1.0, 2.0])) == 6.0
    assert len(calls) == 1
    assert f(Lazy([1.0, 3.0])) == 8.0 and len(calls) == 2


def test_the_store_keeps_the_last_calls_within_its_budget():
    f, calls = _counted(maxsize=2)
    for x in (1.0, 2.0, 3.0):
        f(np.array([x]))
    f(np.array([3.0]))  # kept
    f(np.array([1.0]))  # evicted: computed again
    assert len(calls) == 4
    big = np.zeros(100_000)  # 800 kB, over a quarter of a 1 MB budget: never kept
    h, calls_h = _counted(max_bytes=1 << 20)
    h(big)
    h(big)
    assert len(calls_h) == 2
    f.cache_clear()
    f(np.array([3.0]))
    assert len(calls) == 5


def test_a_memoised_path_is_the_plain_planning_bit_for_bit_and_warns_again():
    from cam.part import load_part
    from cam.plan import _plan_tool_path, plan_tool_path
    from cam.toolpath import ToolPathWarning

    part = load_part(XIONG)
    _plan_tool_path.cache_clear()
    paths = []
    for _ in range(2):  # planned, then from the store: the same warning both times
        with pytest.warns(ToolPathWarning, match="did not converge"):
            paths.append(plan_tool_path(part, max_iter=2, check_grid=(20, 5)))
    plain = _plan_tool_path.uncached(
        part.surface,
        part.tool,
        part.cutting,
        **dict(grid=(20, 10), check_grid=(20, 5), chord_tol=1e-3, overrun=0.1, tol=1e-4),
        **dict(max_iter=2, degree=None, knots=None, targets=None, initial_axis=None),
        leads_of=None,
    )
    for tp in paths:
        assert np.array_equal(tp.cl.tip, plain.cl.tip)
        assert np.array_equal(tp.cl.axis, plain.cl.axis)
        assert np.array_equal(tp.fit.residuals, plain.fit.residuals)
        assert tp.warnings == plain.warnings
    assert paths[0].cl.tip is not paths[1].cl.tip
    # Another part of the same geometry (its name and file aside) shares the path, as its own.
    other = dataclasses.replace(part, name="another name", path=None)
    with pytest.warns(ToolPathWarning, match="did not converge"):
        mine = plan_tool_path(other, max_iter=2, check_grid=(20, 5))
    assert mine.part is other and np.array_equal(mine.cl.tip, plain.cl.tip)
    assert mine.seconds == paths[0].seconds  # the clock readings of the first planning
    assert paths[0].part is part
    # Every array of the CL poses and of both envelope checks, bit for bit.
    for name in ("cl", "check", "initial_check"):
        for f in dataclasses.fields(getattr(plain, name)):
            want = getattr(getattr(plain, name), f.name)
            if isinstance(want, np.ndarray):
                got = getattr(getattr(paths[1], name), f.name)
                assert np.array_equal(got, want, equal_nan=True), (name, f.name)
