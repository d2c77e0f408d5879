"""Specification of protocols: the shipped samples, reference sampling, resolved configuration
and the errors a bad protocol is refused with (file, line, field path, expectation)."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from elps.acquisition.config import SafetyConfig
from elps.acquisition.protocol import (
    Protocol,
    ProtocolError,
    Stage,
    load_protocol,
    parse_protocol,
    reference_arrays,
    resolved_config,
    sample_protocol_path,
)
from elps.acquisition.waveforms import Constant, Harmonics, Ramp, Sines, Table
from elps.errors import InputError
from elps.units import CMH2O_PER_PSI

SAMPLES = ("validation", "fig4_triad", "fig5_invivo", "fig7_ramp", "quickstart")


def refused(text: str, source: str = "bad.yaml", base_dir: Path | None = None) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        parse_protocol(textwrap.dedent(text), source=source, base_dir=base_dir)
    assert isinstance(info.value, InputError)
    return info.value


def assert_problem(err: ProtocolError, line: int, path: str, *expected: str) -> None:
    """The message holds 'file: line N: path: ...' with every expected phrase on that line."""
    prefix = f"{err.source}: line {line}: {path}: "
    lines = [text for text in str(err).splitlines() if text.startswith(prefix)]
    assert lines, f"no problem at {prefix!r} in:\n{err}"
    assert any(all(phrase in text for phrase in expected) for text in lines), str(err)


def stages_yaml(*stages: str) -> str:
    return "name: t\nstages:\n" + "".join(stages)


# --- shipped protocols --------------------------------------------------------------------


@pytest.mark.parametrize("name", SAMPLES)
def test_shipped_protocols_load_and_stay_within_the_limits(name):
    protocol = load_protocol(sample_protocol_path(name))
    refs = reference_arrays(protocol)
    limit = min(protocol.safety.pressure_limit_cmH2O, protocol.rig.sensor_range_psi * CMH2O_PER_PSI)
    assert np.abs(refs.P1).max() <= limit and np.abs(refs.P2).max() <= limit
    fastest = min(protocol.safety.max_waveform_hz, protocol.loop_rate_hz / 10)
    for stage in protocol.stages:
        assert stage.dP.max_frequency_hz() <= fastest
        assert stage.Pavg.max_frequency_hz() <= fastest
    assert protocol.camera.enabled
    assert protocol.backend == "sim"
    assert protocol.name == name


def test_validation_follows_section_2_1():
    protocol = load_protocol(sample_protocol_path("validation"))
    assert [s.duration_s for s in protocol.stages] == [120, 300, 300]
    assert [s.dP for s in protocol.stages] == [Constant(value=v) for v in (0, 0, 1)]
    assert all(s.Pavg == Constant(value=3) for s in protocol.stages)


def test_fig4_varies_dP_then_both_then_Pavg():
    protocol = load_protocol(sample_protocol_path("fig4_triad"))
    refs = reference_arrays(protocol)
    spans = [
        (np.ptp(refs.dP[refs.stage_index == i]), np.ptp(refs.Pavg[refs.stage_index == i]))
        for i in range(3)
    ]
    (dP_a, Pavg_a), (dP_b, Pavg_b), (dP_c, Pavg_c) = spans
    assert dP_a > 2 and Pavg_a == 0
    assert dP_b > 2 and Pavg_b > 2
    assert dP_c == 0 and Pavg_c > 2
    assert [s.duration_s for s in protocol.stages] == [60, 60, 60]
    assert refs.dP.min() >= 0 and refs.dP.max() <= 3  # 1.5 +- 1.5
    assert refs.Pavg.min() >= 1.5 and refs.Pavg.max() <= 4.5  # 3 +- 1.5
    for stage in protocol.stages:  # whole cycles: each stage ends where the next begins
        end = stage.evaluate(np.array([stage.duration_s]))
        assert end[0][0] == pytest.approx(1.5) and end[1][0] == pytest.approx(3)


def test_fig5_has_three_harmonics_with_flow_reversal_every_cycle():
    protocol = load_protocol(sample_protocol_path("fig5_invivo"))
    invivo = protocol.stages[-1]
    assert isinstance(invivo.dP, Harmonics) and len(invivo.dP.amplitudes) == 3
    assert 0.1 <= invivo.dP.fundamental_hz <= 0.2
    assert invivo.Pavg == Constant(value=3)
    assert 120 <= protocol.duration_s <= 180
    period_s = 1 / invivo.dP.fundamental_hz
    for cycle in range(int(invivo.duration_s / period_s)):
        t = cycle * period_s + np.linspace(0, period_s, 200)
        dP = invivo.dP.evaluate(t)
        assert dP.min() < 0 < dP.max()


def test_fig7_equilibrates_then_ramps_dP_0_to_3_over_3_min():
    protocol = load_protocol(sample_protocol_path("fig7_ramp"))
    equilibrate, ramp = protocol.stages
    assert (equilibrate.duration_s, equilibrate.dP, equilibrate.Pavg) == (
        60,
        Constant(value=0),
        Constant(value=3),
    )
    assert ramp.dP == Ramp(start=0, end=3, start_s=0, end_s=180)
    assert ramp.duration_s == 180 and ramp.Pavg == Constant(value=3)


def test_quickstart_is_short_and_shows_every_waveform_kind():
    protocol = load_protocol(sample_protocol_path("quickstart"))
    assert 30 <= protocol.duration_s <= 50
    kinds = {w.type for s in protocol.stages for w in (s.dP, s.Pavg)}
    assert kinds == {"constant", "step", "ramp", "sines", "harmonics", "table"}


def test_invivo_table_samples_the_fig5_harmonics():
    fig5 = load_protocol(sample_protocol_path("fig5_invivo")).stages[-1].dP
    (table,) = [
        s.dP
        for s in load_protocol(sample_protocol_path("quickstart")).stages
        if isinstance(s.dP, Table)
    ]
    assert table.path.name == "invivo_table.csv"
    t_s, values = table.data
    np.testing.assert_allclose(values, fig5.evaluate(t_s), atol=5e-5)  # 4 decimals
    assert table.max_frequency_hz() == pytest.approx(fig5.max_frequency_hz(), abs=2 / t_s[-1])


def test_unknown_sample_name_lists_the_samples():
    with pytest.raises(InputError, match="expected one of: fig4_triad, fig5_invivo"):
        sample_protocol_path("fig6")


# --- reference arrays ---------------------------------------------------------------------


def test_reference_arrays_sample_every_tick_and_switch_stage_at_the_boundary():
    protocol = load_protocol(sample_protocol_path("fig7_ramp"))
    refs = reference_arrays(protocol)
    assert len(refs.t_s) == 240 * 160
    np.testing.assert_array_equal(refs.t_s, np.arange(240 * 160) / 160)
    assert refs.stage_names == ("equilibrate", "ramp")
    assert np.flatnonzero(np.diff(refs.stage_index)).tolist() == [60 * 160 - 1]
    first_ramp_tick = 60 * 160
    assert refs.dP[first_ramp_tick] == 0
    assert refs.dP[first_ramp_tick + 90 * 160] == pytest.approx(1.5)  # mid-ramp
    assert refs.dP[-1] == pytest.approx(3 * (180 - 1 / 160) / 180)
    np.testing.assert_array_equal(refs.Pavg, 3.0)
    np.testing.assert_allclose(refs.P1 - refs.P2, refs.dP)
    np.testing.assert_allclose((refs.P1 + refs.P2) / 2, refs.Pavg)
    with pytest.raises(ValueError):
        refs.dP[0] = 1.0  # read-only


def test_reference_arrays_with_boundaries_between_ticks_and_another_rate():
    protocol = parse_protocol(
        stages_yaml(
            "  - {name: a, duration_s: 0.1, dP: 0, Pavg: 1}\n",
            "  - {name: b, duration_s: 0.2, dP: {type: step, before: 1, after: 2, at_s: 0.1},"
            " Pavg: 1}\n",
            "  - {name: c, duration_s: 0.13, dP: 5, Pavg: 1}\n",
        )
    )
    assert protocol.stage_starts_s == pytest.approx((0, 0.1, 0.3))
    assert protocol.duration_s == pytest.approx(0.43)
    refs = reference_arrays(protocol, rate_hz=10)
    assert len(refs.t_s) == 4  # round(0.43 * 10)
    # 0.1 + 0.2 = 0.30000000000000004 > 3 / 10, yet tick 3 belongs to stage c
    assert refs.stage_index.tolist() == [0, 1, 1, 2]
    assert refs.dP.tolist() == [0, 1, 2, 5]
    assert refs.rate_hz == 10
    with pytest.raises(InputError, match="rate_hz"):
        reference_arrays(protocol, rate_hz=0)


# --- resolved configuration and source ----------------------------------------------------


def test_resolved_config_fills_every_default_and_parses_back(tmp_path):
    protocol = load_protocol(sample_protocol_path("quickstart"))
    config = resolved_config(protocol)
    json.dumps(config)
    assert config["loop_rate_hz"] == 160 and config["backend"] == "sim" and config["port"] is None
    assert config["rig"]["sensor_range_psi"] == 1.0
    assert config["safety"] == SafetyConfig().model_dump(mode="json")
    stages = {s["name"]: s for s in config["stages"]}
    assert stages["sines"]["Pavg"]["components"][0]["phase_deg"] == 0
    assert stages["table"]["dP"]["time_column"] == "t_s"
    assert Path(stages["table"]["dP"]["file"]).is_absolute()

    elsewhere = tmp_path / "copy.yaml"
    elsewhere.write_text(yaml.safe_dump(config))
    assert resolved_config(load_protocol(elsewhere)) == config


def test_ramp_end_defaults_to_the_end_of_its_stage():
    protocol = parse_protocol(
        stages_yaml("  - {name: a, duration_s: 42, dP: {type: ramp, start: 0, end: 3}, Pavg: 3}\n")
    )
    assert protocol.stages[0].dP.end_s == 42
    assert resolved_config(protocol)["stages"][0]["dP"]["end_s"] == 42


def test_source_text_is_kept_verbatim():
    path = sample_protocol_path("validation")
    protocol = load_protocol(path)
    assert protocol.source == str(path)
    assert protocol.source_text == path.read_text()
    built = Protocol(name="py", stages=[Stage(name="a", duration_s=1, dP=0, Pavg=3)])
    assert yaml.safe_load(built.source_text) == resolved_config(built)


def test_protocols_built_in_python_are_checked_too():
    with pytest.raises(ValidationError, match=r"stages\[0\]: P1 = Pavg \+ dP/2 reaches 70"):
        Protocol(name="py", stages=[Stage(name="a", duration_s=1, dP=0, Pavg=70)])


# --- errors -------------------------------------------------------------------------------


def test_yaml_syntax_error_names_file_and_line():
    err = refused("name: t\nstages:\n  - name: a\n    dP: [1, 2\n    Pavg: 3\n")
    assert len(err.problems) == 1
    assert_problem(err, 5, "(YAML)", "expected ',' or ']'", "expected valid YAML")


def test_characters_yaml_does_not_allow_are_located():
    err = refused("name: t\nstages:\n  - \x07\n")
    assert_problem(err, 3, "(YAML)", "special characters are not allowed", "expected printable")


def test_unknown_keys_are_refused_everywhere_with_a_suggestion():
    err = refused(
        """\
        name: t
        seeed: 3
        rig: {plunger_area_mm: 1.7}
        stages:
          - name: a
            duration_s: 10
            dP:
              type: sines
              components:
                - {amplitude: 1, frequncy_hz: 0.1}
            Pavg: 3
            notes: hello
        """
    )
    assert_problem(err, 2, "seeed", "unknown key", "did you mean 'seed'", "expected one of: name")
    assert_problem(err, 3, "rig.plunger_area_mm", "did you mean 'plunger_area_mm2'")
    assert_problem(
        err,
        10,
        "stages[0].dP.components[0].frequncy_hz",
        "did you mean 'frequency_hz'",
        "expected one of: amplitude, frequency_hz, phase_deg",
    )
    assert_problem(err, 10, "stages[0].dP.components[0].frequency_hz", "required key missing")
    assert_problem(err, 12, "stages[0].notes", "did you mean 'note'")


def test_wrong_types_name_the_value_and_the_expectation():
    err = refused(
        """\
        name: t
        loop_rate_hz: fast
        backend: arduino
        camera: {enabled: maybe}
        stages:
          - name: a
            duration_s: 10
            dP: high
            Pavg: {type: sine, offset: 3}
        """
    )
    assert_problem(err, 2, "loop_rate_hz", "expected a valid number", "got 'fast'")
    assert_problem(err, 3, "backend", "expected 'sim', 'uno32' or 'link'", "got 'arduino'")
    assert_problem(err, 4, "camera.enabled", "expected a valid boolean", "got 'maybe'")
    assert_problem(err, 8, "stages[0].dP", "got 'high'", "expected a number", "table")
    assert_problem(err, 9, "stages[0].Pavg.type", "unknown waveform type 'sine'", "sines")


def test_missing_required_keys_point_at_the_mapping_that_lacks_them():
    err = refused(
        """\
        stages:
          - name: a
            dP: {type: step, before: 0, after: 1}
            Pavg: 3
          - name: b
            duration_s: 1
            Pavg: 3
        """
    )
    assert_problem(err, 1, "name", "required key missing")
    assert_problem(err, 2, "stages[0].duration_s", "required key missing")
    assert_problem(err, 3, "stages[0].dP.at_s", "required key missing")
    assert_problem(err, 5, "stages[1].dP", "required key missing")
    assert len(err.problems) == 4


@pytest.mark.parametrize("duration", ["0", "-5", ".inf"])
def test_durations_must_be_positive_and_finite(duration):
    err = refused(stages_yaml(f"  - name: a\n    duration_s: {duration}\n    dP: 0\n    Pavg: 3\n"))
    assert_problem(err, 4, "stages[0].duration_s", "expected")


def test_empty_stage_list_and_non_mapping_documents():
    assert_problem(refused("name: t\nstages: []\n"), 2, "stages", "0 item(s); expected at least 1")
    assert_problem(refused("- 1\n- 2\n"), 1, "(top level)", "got list; expected a mapping")
    assert_problem(refused(""), 1, "(top level)", "got nothing; expected a mapping")


def test_pressure_beyond_the_safety_limit_names_stage_sensor_and_time():
    err = refused(
        stages_yaml(
            "  - name: ok\n    duration_s: 5\n    dP: 0\n    Pavg: 3\n",
            "  - name: too_high\n    duration_s: 10\n"
            "    dP: {type: ramp, start: 0, end: 20, start_s: 5}\n    Pavg: 55\n",
        )
    )
    # P1 = 55 + dP/2 passes 60 cmH2O when dP > 10, i.e. after t = 7.5 s; worst at the last tick
    assert_problem(
        err,
        7,
        "stages[1]",
        "P1 = Pavg + dP/2 reaches 64.99 cmH2O at 9.994 s into the stage",
        "expected |P1| <= 60 cmH2O (safety.pressure_limit_cmH2O)",
    )
    assert len(err.problems) == 1  # P2 = 55 - dP/2 stays within


def test_pressure_beyond_the_sensor_range():
    err = refused(
        """\
        name: t
        rig: {sensor_range_psi: 0.5}
        safety: {pressure_limit_cmH2O: 100}
        stages:
          - {name: a, duration_s: 4, dP: 0, Pavg: -40}
        """
    )
    half_psi = 0.5 * CMH2O_PER_PSI
    for sensor in ("P1", "P2"):
        assert_problem(
            err,
            5,
            "stages[0]",
            f"{sensor} = Pavg",
            "reaches -40 cmH2O",
            f"expected |{sensor}| <= {half_psi:.4g} cmH2O (sensor range, rig.sensor_range_psi",
        )


def test_waveforms_faster_than_the_safety_limit_or_the_loop():
    text = """\
        name: t
        loop_rate_hz: {rate}
        stages:
          - name: a
            duration_s: 10
            dP:
              type: sines
              components:
                - {{amplitude: 1, frequency_hz: 0.5}}
                - {{amplitude: 1, frequency_hz: 4}}
                - {{amplitude: 0, frequency_hz: 40}}
            Pavg:
              type: harmonics
              offset: 3
              fundamental_hz: 1.5
              amplitudes: [1, 0.1, 0.1, 0.1]
              phases_deg: [0, 0, 0, 0]
        """
    at_160 = refused(text.format(rate=160))  # limit: safety.max_waveform_hz = 5 Hz
    assert_problem(
        at_160,
        15,
        "stages[0].Pavg.fundamental_hz",
        "harmonic 4 at 6 Hz",
        "expected components <= 5 Hz (safety.max_waveform_hz = 5 Hz, loop_rate_hz / 10 = 16 Hz)",
    )
    assert len(at_160.problems) == 1  # 4 Hz passes, the silent 40 Hz component does not count

    at_30 = refused(text.format(rate=30))  # limit: loop_rate_hz / 10 = 3 Hz
    assert_problem(
        at_30,
        10,
        "stages[0].dP.components[1].frequency_hz",
        "component at 4 Hz",
        "faster than the loop can follow",
        "expected components <= 3 Hz",
    )
    assert len(at_30.problems) == 2


def test_speed_and_pressure_problems_are_reported_together():
    err = refused(
        stages_yaml(
            "  - name: a\n    duration_s: 10\n",
            "    dP: {type: sines, components: [{amplitude: 1, frequency_hz: 8}]}\n    Pavg: 3\n",
            "  - {name: b, duration_s: 10, dP: 0, Pavg: 61}\n",
        )
    )
    assert_problem(err, 5, "stages[0].dP.components[0].frequency_hz", "component at 8 Hz")
    assert_problem(err, 7, "stages[1]", "P1 = Pavg + dP/2 reaches 61 cmH2O")
    assert_problem(err, 7, "stages[1]", "P2 = Pavg - dP/2 reaches 61 cmH2O")


def test_fast_table_is_refused_by_its_spectrum(tmp_path):
    t = np.arange(0, 10, 0.01)
    rows = "\n".join(f"{ti:.2f},{np.sin(2 * np.pi * 8 * ti):.5f}" for ti in t)
    (tmp_path / "fast.csv").write_text("t_s,dP\n" + rows + "\n")
    err = refused(
        stages_yaml(
            "  - name: a\n    duration_s: 10\n"
            "    dP: {type: table, file: fast.csv, value_column: dP}\n    Pavg: 3\n"
        ),
        base_dir=tmp_path,
    )
    assert_problem(
        err,
        5,
        "stages[0].dP.file",
        "fast.csv has 1 % of its spectral energy above 8",
        "expected components <= 5 Hz",
    )


@pytest.mark.parametrize(
    "csv_text, expected",
    [
        (None, "table file not found"),
        ("t_s,dP\n0,1\n1,oops\n", "line 3 (data row 2): dP = 'oops'; expected a finite number"),
        ("t_s,dP\n0,1\n2,2\n1,3\n", "line 4 (data row 3): t_s = 1 after 2; expected strictly"),
        ("time,dP\n0,1\n1,2\n", "no column 't_s' in the header; the columns are time, dP"),
    ],
)
def test_table_problems_name_the_csv_file_and_row(tmp_path, csv_text, expected):
    (tmp_path / "sub").mkdir()
    if csv_text is not None:
        (tmp_path / "sub" / "p.csv").write_text(csv_text)
    protocol_file = tmp_path / "protocol.yaml"
    protocol_file.write_text(
        stages_yaml(
            "  - name: a\n    duration_s: 3\n"
            "    dP: {type: table, file: sub/p.csv, value_column: dP}\n    Pavg: 3\n"
        )
    )
    with pytest.raises(ProtocolError) as info:
        load_protocol(protocol_file)
    assert_problem(info.value, 5, "stages[0].dP.file", f"{tmp_path / 'sub' / 'p.csv'}: ", expected)


def test_step_and_ramp_times_must_lie_within_their_stage():
    err = refused(
        stages_yaml(
            "  - name: a\n    duration_s: 10\n",
            "    dP: {type: step, before: 0, after: 1, at_s: 12}\n",
            "    Pavg: {type: ramp, start: 3, end: 4, start_s: 2, end_s: 11}\n",
            "  - name: b\n    duration_s: 10\n    dP: 0\n",
            "    Pavg: {type: ramp, start: 3, end: 4, start_s: 6, end_s: 5}\n",
        )
    )
    assert_problem(err, 5, "stages[0].dP.at_s", "expected at_s < the stage's duration_s = 10 s")
    assert_problem(err, 6, "stages[0].Pavg.end_s", "expected end_s <= the stage's duration_s")
    assert_problem(err, 10, "stages[1].Pavg.end_s", "expected end_s > start_s")


def test_stage_names_are_unique_and_stages_last_at_least_a_tick():
    err = refused(
        stages_yaml(
            "  - {name: a, duration_s: 10, dP: 0, Pavg: 3}\n",
            "  - {name: a, duration_s: 0.001, dP: 0, Pavg: 3}\n",
        )
    )
    assert_problem(err, 4, "stages[1].name", "also the name of stages[0]", "expected unique")
    assert_problem(err, 4, "stages[1].duration_s", "expected at least 1 / loop_rate_hz = 0.00625 s")


def test_duplicate_keys_are_refused():
    err = refused(
        "name: t\nstages:\n  - name: a\n    duration_s: 1\n    duration_s: 2\n"
        "    dP: 0\n    Pavg: 3\n"
    )
    assert_problem(err, 5, "stages[0].duration_s", "given again (first at line 4)")


def test_several_problems_are_reported_together_in_file_order():
    err = refused(
        """\
        name: t
        seed: -1
        stages:
          - name: a
            duration_s: 0
            dP: {type: harmonics, fundamental_hz: 0.1, amplitudes: [1, 2], phases_deg: [0]}
            Pavg: 3
        """,
        source="several.yaml",
    )
    assert str(err).splitlines()[0] == "several.yaml: 3 problems in the protocol:"
    assert [(p.line, p.path) for p in err.problems] == [
        (2, "seed"),
        (5, "stages[0].duration_s"),
        (6, "stages[0].dP.phases_deg"),
    ]
    assert "1 phases for 2 amplitudes; expected one phase per harmonic" in err.problems[2].message


def test_missing_protocol_file(tmp_path):
    with pytest.raises(InputError, match=r"nope.yaml: protocol file not found"):
        load_protocol(tmp_path / "nope.yaml")


def test_waveform_models_are_the_documented_kinds():
    protocol = load_protocol(sample_protocol_path("fig4_triad"))
    assert isinstance(protocol.stages[0].dP, Sines)
