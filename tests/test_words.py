"""How the report words a fitted candidate: an effect's own explain hook, else the first
sentence of its docstring (whole, however many lines it spans), with the fitted values."""

from __future__ import annotations

import pytest

from compensation.diagnose.words import explain, first_sentence


class _Waviness:
    """Periodic error of the flank along the cut, e.g. from a
    worn ball screw (amplitude and wavelength). The second sentence is not shown.

    Parameters: ...
    """


class _Explained:
    """Not used: the hook wins."""

    @staticmethod
    def explain(values):
        return f"a waviness of {values['amp'] * 1000:.0f} um"


def test_a_plugin_without_explain_is_read_by_its_whole_first_sentence():
    text = explain("Waviness", _Waviness, {"amp": 0.012, "wavelength": 8.0})
    assert text.startswith(
        "consistent with Waviness (Periodic error of the flank along the cut, e.g. from a "
        "worn ball screw (amplitude and wavelength)): "
    )
    assert "amp = " in text and "wavelength = " in text
    assert "second sentence" not in text


def test_a_plugins_explain_hook_gives_the_reading():
    assert explain("Explained", _Explained, {"amp": 0.03}) == "a waviness of 30 um"


@pytest.mark.parametrize(
    ("doc", "first"),
    [
        ("One line", "One line"),
        ("Ends at 1.2 mm. Then more.", "Ends at 1.2 mm"),
        ("No full stop\n\nA second paragraph.", "No full stop"),
        ("See Fig. 3 and cf. the paper. Next.", "See Fig. 3 and cf. the paper"),
        (None, ""),
    ],
)
def test_first_sentence(doc, first):
    assert first_sentence(doc) == first


def test_every_repeatable_library_effect_has_words_of_its_own():
    """A library effect is read in the report's words, its fitted values in them, not by
    the docstring fallback (which names the class and repeats its parameters)."""
    from compensation.effects import EFFECTS, PathRepeatability

    for cls in EFFECTS:
        if cls is PathRepeatability:  # noise, never a candidate
            continue
        values = {p.name: 0.4 * p.bounds[1] or 1e-3 for p in cls.params}
        text = explain(cls.__name__, cls, values)
        assert not text.startswith(f"consistent with {cls.__name__} ("), text
        assert "consistent with" in text, text
