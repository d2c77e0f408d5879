"""Specification of the reference waveforms: hand-computed values, conventions, table files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from elps.acquisition.waveforms import (
    Constant,
    Harmonics,
    Ramp,
    SineComponent,
    Sines,
    Step,
    Table,
    Waveform,
    read_table_csv,
    spectral_bandwidth_hz,
)
from elps.errors import InputError

WAVEFORM = TypeAdapter(Waveform)


def sines(offset: float, *components: tuple[float, float, float]) -> Sines:
    return Sines(
        offset=offset,
        components=[
            SineComponent(amplitude=a, frequency_hz=f, phase_deg=p) for a, f, p in components
        ],
    )


def write_csv(folder: Path, text: str, name: str = "table.csv") -> Path:
    path = folder / name
    path.write_text(text)
    return path


# --- analytic waveforms -------------------------------------------------------------------


def test_bare_number_is_a_constant_and_keeps_the_shape_of_t():
    waveform = WAVEFORM.validate_python(3)
    assert waveform == Constant(value=3.0)
    t = np.zeros((4, 5))
    assert waveform.evaluate(t).shape == (4, 5)
    np.testing.assert_array_equal(waveform.evaluate(t), 3.0)
    assert waveform.max_frequency_hz() == 0


@pytest.mark.parametrize("value", [True, "3", [1, 2]])
def test_what_is_neither_number_nor_mapping_is_refused(value):
    with pytest.raises(ValidationError, match="expected a number .* or a mapping with a 'type'"):
        WAVEFORM.validate_python(value)


def test_step_switches_at_its_edge():
    step = Step(before=0.5, after=2.0, at_s=1.0)
    np.testing.assert_array_equal(
        step.evaluate(np.array([0.0, 0.999, 1.0, 1.001, 5.0])), [0.5, 0.5, 2.0, 2.0, 2.0]
    )
    assert step.max_frequency_hz() == 0


def test_ramp_holds_before_and_after_and_is_continuous_at_its_ends():
    ramp = Ramp(start=1.0, end=3.0, start_s=2.0, end_s=6.0)
    np.testing.assert_allclose(
        ramp.evaluate(np.array([0.0, 2.0, 3.0, 4.0, 6.0, 9.0])), [1.0, 1.0, 1.5, 2.0, 3.0, 3.0]
    )
    eps = 1e-9
    for edge_s in (2.0, 6.0):
        below, above = ramp.evaluate(np.array([edge_s - eps, edge_s + eps]))
        assert abs(above - below) < 1e-8  # slope 0.5 cmH2O/s times 2 eps
    assert ramp.max_frequency_hz() == 0


def test_ramp_must_end_after_it_starts():
    with pytest.raises(ValidationError, match="expected end_s > start_s"):
        Ramp(start=0, end=1, start_s=5, end_s=5)


def test_sines_against_hand_computed_values():
    # 1 + 2 sin(2 pi 0.25 t) + 0.5 sin(2 pi t + 90 deg)
    waveform = sines(1.0, (2.0, 0.25, 0.0), (0.5, 1.0, 90.0))
    np.testing.assert_allclose(
        waveform.evaluate(np.array([0.0, 1.0, 2.0, 3.0, 0.5])),
        [1.5, 3.5, 1.5, -0.5, 1 + 2 * np.sin(np.pi / 4) - 0.5],
        atol=1e-12,
    )
    assert waveform.max_frequency_hz() == 1.0


def test_phase_convention_sine_starts_at_offset_rising_90_is_crest_minus_90_is_trough():
    t = np.array([0.0, 1e-3])
    rising = Harmonics(offset=3, fundamental_hz=0.5, amplitudes=[1], phases_deg=[0]).evaluate(t)
    assert rising[0] == pytest.approx(3.0) and rising[1] > rising[0]
    crest = Harmonics(offset=3, fundamental_hz=0.5, amplitudes=[1], phases_deg=[90]).evaluate(t)
    assert crest[0] == pytest.approx(4.0)
    trough = Harmonics(offset=3, fundamental_hz=0.5, amplitudes=[1], phases_deg=[-90]).evaluate(t)
    assert trough[0] == pytest.approx(2.0)


def test_harmonics_put_the_kth_entry_at_k_times_the_fundamental():
    third_only = Harmonics(offset=0, fundamental_hz=0.5, amplitudes=[0, 0, 1], phases_deg=[0, 0, 0])
    t = np.linspace(0, 4, 101)
    np.testing.assert_allclose(third_only.evaluate(t), np.sin(2 * np.pi * 1.5 * t), atol=1e-12)
    assert third_only.max_frequency_hz() == pytest.approx(1.5)

    series = Harmonics(
        offset=0.5, fundamental_hz=0.15, amplitudes=[1.0, 0.45, 0.2], phases_deg=[0, -90, 180]
    )
    same = sines(0.5, (1.0, 0.15, 0), (0.45, 0.3, -90), (0.2, 0.45, 180))
    np.testing.assert_allclose(series.evaluate(t), same.evaluate(t), atol=1e-12)
    np.testing.assert_allclose(series.evaluate(t + 1 / 0.15), series.evaluate(t), atol=1e-9)


def test_max_frequency_ignores_silent_components():
    assert sines(0, (1, 0.2, 0), (0, 50, 0)).max_frequency_hz() == 0.2
    silent_top = Harmonics(offset=0, fundamental_hz=1, amplitudes=[1, 0.5, 0], phases_deg=[0, 0, 0])
    assert silent_top.max_frequency_hz() == 2


def test_harmonics_need_one_phase_per_amplitude():
    with pytest.raises(ValidationError, match="2 phases for 3 amplitudes"):
        Harmonics(offset=0, fundamental_hz=1, amplitudes=[1, 2, 3], phases_deg=[0, 0])


@pytest.mark.parametrize(
    "data, field",
    [
        ({"type": "step", "before": 0, "after": 1, "at_s": -1}, "at_s"),
        ({"type": "constant", "value": float("nan")}, "value"),
        (
            {"type": "harmonics", "fundamental_hz": 0, "amplitudes": [1], "phases_deg": [0]},
            "fundamental_hz",
        ),
        ({"type": "sines", "components": []}, "components"),
        ({"type": "sines", "components": [{"amplitude": 1, "frequency_hz": -1}]}, "frequency_hz"),
        ({"type": "ramp", "start": 0, "end": 1, "end_s": 2, "slope": 1}, "slope"),
    ],
)
def test_out_of_range_or_unknown_fields_are_refused(data, field):
    with pytest.raises(ValidationError) as info:
        WAVEFORM.validate_python(data)
    assert field in {loc for err in info.value.errors() for loc in err["loc"]}


# --- tables -------------------------------------------------------------------------------


def test_table_interpolates_linearly_and_holds_its_end_values(tmp_path):
    write_csv(tmp_path, "t_s,dP_cmH2O,other\n1,0,9\n2,2,9\n4,1,9\n")
    table = Table.model_validate(
        {"type": "table", "file": "table.csv", "value_column": "dP_cmH2O"},
        context={"base_dir": tmp_path},
    )
    assert table.path == (tmp_path / "table.csv").resolve()
    np.testing.assert_allclose(
        table.evaluate(np.array([0.0, 1.0, 1.5, 2.0, 3.0, 4.0, 10.0])),
        [0.0, 0.0, 1.0, 2.0, 1.5, 1.0, 1.0],
    )
    t_s, values = table.data
    np.testing.assert_array_equal(t_s, [1, 2, 4])
    np.testing.assert_array_equal(values, [0, 2, 1])
    assert table.model_dump()["file"] == str(table.path)


def test_table_columns_can_be_named_and_comments_and_blank_lines_are_skipped(tmp_path):
    path = write_csv(tmp_path, "# a recording\ntime,p\n\n0,1\n# pause\n1,3\n")
    t_s, values = read_table_csv(path, "time", "p")
    np.testing.assert_array_equal(t_s, [0, 1])
    np.testing.assert_array_equal(values, [1, 3])


@pytest.mark.parametrize(
    "text, expected",
    [
        ("", "empty table"),
        ("t_s,dP\n0,1\n", r"1 data row\(s\); expected at least two"),
        ("t_s,dp\n0,1\n1,2\n", r"line 1: no column 'dP' in the header; the columns are t_s, dp"),
        ("t_s,dP\n0,1\n1,abc\n", r"line 3 \(data row 2\): dP = 'abc'; expected a finite number"),
        ("t_s,dP\n0,1\n1,nan\n", r"line 3 \(data row 2\): dP = 'nan'; expected a finite number"),
        ("t_s,dP\n0,1\n1\n", r"line 3 \(data row 2\): 1 cells; expected 2"),
        ("# c\nt_s,dP\n0,1\n2,2\n2,3\n", r"line 5 \(data row 3\): t_s = 2 after 2; expected str"),
        ("t_s,dP\n0,1\n2,2\n1,3\n", r"line 4 \(data row 3\): t_s = 1 after 2; expected strictly"),
    ],
)
def test_malformed_tables_name_the_file_and_line(tmp_path, text, expected):
    path = write_csv(tmp_path, text, "bad.csv")
    with pytest.raises(InputError, match=expected) as info:
        read_table_csv(path, "t_s", "dP")
    assert str(info.value).startswith(f"{path}: ")


def test_missing_table_file_is_named(tmp_path):
    with pytest.raises(InputError, match="nope.csv: table file not found"):
        read_table_csv(tmp_path / "nope.csv", "t_s", "dP")


# --- spectral bandwidth of tables ---------------------------------------------------------


@pytest.mark.parametrize("record_s", [20.0, 17.0, 60.0])
def test_bandwidth_finds_the_highest_significant_component(record_s):
    t = np.arange(0, record_s + 1e-9, 0.05)
    values = 0.6 + 1.2 * np.sin(2 * np.pi * 0.15 * t) + 0.3 * np.sin(2 * np.pi * 0.45 * t + 1)
    estimate = spectral_bandwidth_hz(t, values)
    assert 0.45 - 1 / record_s <= estimate <= 0.45 + 2 / record_s  # Hann resolution ~ 2 / T


def test_bandwidth_of_constant_ramp_and_noise():
    t = np.arange(0, 30, 0.01)
    assert spectral_bandwidth_hz(t, np.full_like(t, 2.0)) == 0
    assert spectral_bandwidth_hz(t, 0.1 * t) < 3 / 30  # a ramp is slow, not broadband
    noise = np.random.default_rng(0).normal(size=t.size)
    assert spectral_bandwidth_hz(t, noise) > 40  # white noise fills the band up to 50 Hz


def test_bandwidth_of_an_irregularly_sampled_table():
    # a jittered 100 Hz grid: rows 6 to 14 ms apart
    t = np.arange(4000) * 0.01 + np.random.default_rng(1).uniform(-0.002, 0.002, 4000)
    values = np.sin(2 * np.pi * 2.0 * t)
    assert spectral_bandwidth_hz(t, values) == pytest.approx(2.0, abs=2 / 40)
