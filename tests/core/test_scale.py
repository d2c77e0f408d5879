"""The scale calibration file: written all or nothing, read back the same, refused with the
file and the field named when it is not one; a protocol's camera.um_per_px may name it."""

from __future__ import annotations

import json

import pytest
from conftest import small_protocol

from elps.acquisition.protocol import ProtocolError, load_protocol, parse_protocol, resolved_config
from elps.errors import InputError
from elps.scale import ScaleCalibration, load_scale, save_scale

SCALE = ScaleCalibration(
    um_per_px=1.25,
    standard_error_um_per_px=0.0004,
    ci95_um_per_px=(1.2492, 1.2508),
    spacing_um=10.0,
    period_px=8.0,
    period_standard_error_px=0.0026,
    angle_deg=12.5,
    n_lines=61,
    image="/data/micrometer.png",
    created_utc="2026-12-16T18:00:00.000+00:00",
    package_version="0.1.0",
)


def test_a_saved_scale_reads_back_the_same(tmp_path):
    path = save_scale(tmp_path / "scale.json", SCALE)
    assert load_scale(path) == SCALE
    data = json.loads(path.read_text())
    assert data["format"] == "elps-scale" and data["format_version"] == 1
    assert not list(tmp_path.glob("*.tmp"))


def test_an_existing_file_is_replaced_only_with_force(tmp_path):
    path = tmp_path / "scale.json"
    path.write_text("{}")
    with pytest.raises(InputError, match=r"scale\.json: already exists; give --force"):
        save_scale(path, SCALE)
    assert path.read_text() == "{}"
    save_scale(path, SCALE, force=True)
    assert load_scale(path) == SCALE


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"format": "other"}, "not a scale calibration file"),
        ({"format_version": 2}, "format_version 2; expected 1"),
        ({"um_per_px": -1.0}, "um_per_px is -1.0; expected a number > 0"),
        ({"um_per_px": "1.2"}, "um_per_px is '1.2'; expected a finite number"),
        ({"period_standard_error_px": -0.1}, "period_standard_error_px is -0.1; expected"),
        ({"ci95_um_per_px": [1.3, 1.4]}, "ci95_um_per_px is .*around um_per_px"),
        ({"n_lines": 1}, "n_lines is 1; expected an integer >= 2"),
        ({"image": None}, "image is None; expected a text"),
    ],
)
def test_a_bad_field_is_named_with_the_file(tmp_path, change, expected):
    path = tmp_path / "scale.json"
    path.write_text(json.dumps({**SCALE.to_dict(), **change}))
    with pytest.raises(InputError, match=rf"scale\.json: {expected}"):
        load_scale(path)


def test_a_missing_field_a_missing_file_and_bad_json_are_named(tmp_path):
    data = SCALE.to_dict()
    del data["spacing_um"]
    path = tmp_path / "scale.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"scale\.json: field spacing_um missing"):
        load_scale(path)
    with pytest.raises(InputError, match=r"nowhere\.json: scale calibration file not found"):
        load_scale(tmp_path / "nowhere.json")
    path.write_text("{")
    with pytest.raises(InputError, match=r"scale\.json: line 1: not valid JSON"):
        load_scale(path)


def test_a_protocol_reads_um_per_px_from_a_scale_file_beside_it(tmp_path, write_protocol):
    save_scale(tmp_path / "scale.json", SCALE)
    data = small_protocol(camera=True)
    data["camera"]["um_per_px"] = "scale.json"
    protocol = load_protocol(write_protocol(data))
    assert protocol.camera.um_per_px == 1.25
    assert protocol.camera.um_per_px_file == str((tmp_path / "scale.json").resolve())
    # the resolved configuration (stored in the run's metadata) parses back the same
    again = parse_protocol(json.dumps(resolved_config(protocol)))
    assert again.camera == protocol.camera


def test_a_bad_scale_file_in_a_protocol_is_refused_at_its_line(tmp_path, write_protocol):
    data = small_protocol(camera=True)
    data["camera"]["um_per_px"] = "missing.json"
    with pytest.raises(ProtocolError, match=r"camera\.um_per_px: .*missing\.json: scale "):
        load_protocol(write_protocol(data))
    save_scale(tmp_path / "scale.json", SCALE)
    data["camera"]["um_per_px"] = 2.0
    data["camera"]["um_per_px_file"] = "scale.json"
    with pytest.raises(ProtocolError, match=r"camera\.um_per_px: 2\.0 but the scale file"):
        load_protocol(write_protocol(data))
