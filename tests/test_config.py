"""Config presets, immutability and validation."""

import dataclasses
from pathlib import Path

import nlwfs
import pytest


def test_paper_preset_matches_table1():
    c = nlwfs.Config.preset("paper")
    assert c.wavelength_m == 1e-6 and c.diameter_m == 8.0
    assert c.pupil_pixels == 256 and c.output_pixels == 64
    assert c.filter_halfwidth_lod == 50 and c.focal_sampling == 2
    assert c.actuators_across == 32 and c.photons == 1e6
    assert c.gain == 0.3 and c.leakage == 0.003 and c.loop_hz == 1000
    assert c.r0_wavelength_m == 550e-9


def test_immutable_and_replace():
    c = nlwfs.Config.preset("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.beta = 0.5
    d = c.replace(beta=1.0)
    assert d.beta == 1.0 and c.beta == pytest.approx(1 / 3)
    assert d.hash() != c.hash()
    assert c.replace(name="other").hash() == c.hash()


@pytest.mark.parametrize(
    "field,value",
    [
        ("beta", -0.1),
        ("beta", 1.5),
        ("photons", 0),
        ("photons", -5),
        ("pupil_pixels", 0),
        ("output_pixels", -1),
        ("diameter_m", 0.0),
        ("filter_halfwidth_lod", 1000.0),
        ("focal_sampling", 2.3),
        ("gain", 2.5),
        ("r0_m", 0.0),
        ("wind_ms", -1.0),
        ("pupil_pixels", 12.5),
    ],
)
def test_invalid_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        nlwfs.Config.preset("paper", **{field: value})


def test_unknown_field_and_preset():
    with pytest.raises(ValueError, match="unknown config field"):
        nlwfs.Config.preset("paper", colour="blue")
    with pytest.raises(ValueError, match="unknown preset"):
        nlwfs.Config.preset("nope")


def test_json_round_trip():
    c = nlwfs.Config.preset("quick", beta=1.0)
    assert nlwfs.Config.from_json(c.to_json()) == c


@pytest.mark.parametrize(
    "field, value",
    [
        ("r0_m", 1e-9),  # issue #27 item 2: Strehl 51,335 in a closed loop before
        ("photons", 3.4e38),  # item 10: all-zero frames before
        ("influence_sigma_pitch", 1e6),  # item 15: an all-zero MVM before
        ("influence_cutoff_pitch", 0.1),
    ],
)
def test_fields_outside_the_models_range_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        nlwfs.Config.preset("quick", **{field: value})


def test_the_papers_seeing_range_is_accepted():
    for r0 in (0.067, 0.1, 0.2, 0.02):
        assert nlwfs.Config.preset("paper", r0_m=r0).r0_m == r0


def test_extra_notes_do_not_change_the_hash():
    """#27 item 16: the free-form `extra` field is user notes, not physics: it must not make an
    MVM or model look as if made for another system; physical fields still do. The hashes of
    configs without notes are unchanged (the committed quick-run report quotes its hash)."""
    base = nlwfs.Config.preset("quick")
    noted = nlwfs.Config.preset("quick", extra={"note": "bench run 3", "operator": "me"})
    assert noted.hash() == base.hash()
    assert noted != base  # the notes are still part of the config itself
    assert nlwfs.Config.preset("quick", photons=5e5).hash() != base.hash()
    report = Path(__file__).resolve().parents[1] / "docs" / "quick-run" / "report.md"
    if report.exists():
        assert f"hash `{base.hash()}`" in report.read_text()


def test_config_json_that_is_not_an_object_is_a_value_error():
    """Found by tests/test_dataset_fuzz.py: a dataset whose stored config was the JSON text "0"
    raised TypeError from deep inside."""
    for text in ("0", "[1, 2]", '"paper"', "null", "{", ""):
        with pytest.raises(ValueError, match="config"):
            nlwfs.Config.from_json(text)


def test_numpy_scalars_accepted_and_non_finite_named():
    """Issue #27 (messages): np.float32/np.int64 values were refused; NaN, inf and oversized
    integers were reported as `invalid config field 'config': cannot parse config JSON`."""
    import numpy as np

    c = nlwfs.Config.preset("quick", iterations=np.int64(50), r0_m=np.float64(0.15))
    assert c == nlwfs.Config.preset("quick", iterations=50, r0_m=0.15)
    assert type(c.iterations) is int and type(c.r0_m) is float
    assert nlwfs.Config.preset("quick", iterations=np.float64(50.0)).iterations == 50
    for field, bad, msg in (
        ("r0_m", float("nan"), "`r0_m` must be finite"),
        ("gain", float("inf"), "`gain` must be finite"),
        ("photons", np.float32("-inf"), "`photons` must be finite"),
        ("iterations", 10**30, r"`iterations` must be <= 2\*\*63 - 1"),
        ("iterations", float("nan"), "`iterations` must be finite"),
        ("iterations", np.bool_(True), "`iterations` must be an integer"),
        ("r0_m", np.bool_(True), "`r0_m` must be a number"),
    ):
        with pytest.raises(ValueError, match=msg):
            nlwfs.Config.preset("quick", **{field: bad})
