import dataclasses
import math

import pytest

from pwmctl.params import (
    BAR,
    LPM,
    MM3_PER_BAR,
    RPM,
    Circuit,
    OperatingPoint,
    ParameterError,
    ValveGeometry,
    ValveParams,
    iter_parameters,
    preset,
    with_overrides,
)


def test_preset_holds_the_values_of_section_3(thesis):
    c, g = thesis.circuit, thesis.geometry
    assert c.pump_flow == pytest.approx(12 * LPM)
    assert c.discharge_coefficient == 0.7
    assert c.oil_density == 800
    assert c.check_valve_resistance == pytest.approx(0.05 * BAR / LPM)
    assert c.compliance / MM3_PER_BAR == pytest.approx(1.73, abs=0.005)  # C = V/beta = 1.73 mm^3/bar
    assert g.shaft_diameter == pytest.approx(19.05e-3) and g.diamond_side == pytest.approx(5.81e-3)
    assert thesis.cycle_period == pytest.approx(1 / 60)  # 1800 rpm, two cycles per revolution


def test_sleeve_stroke_of_eq_3_1_is_the_literal_window_limit(thesis):
    g = dataclasses.replace(thesis.geometry, porting_travel_factor=1.0)
    stroke = math.pi * g.shaft_diameter * math.tan(math.pi / 4) / 4  # Eq. 3.1
    assert g.sleeve_position(g.max_sleeve_factor) == pytest.approx(stroke)


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: Circuit(pump_flow=-1e-4), "circuit.pump_flow_lpm"),
        (lambda: Circuit(pump_volume=0.0), "circuit.pump_volume_cc"),
        (lambda: Circuit(oil_density=math.nan), "circuit.oil_density_kg_m3"),
        (lambda: Circuit(discharge_coefficient=1.5), "circuit.discharge_coefficient"),
        (lambda: ValveGeometry(shaft_diameter=math.inf), "geometry.shaft_diameter_mm"),
        (lambda: ValveGeometry(cycles_per_revolution=1.5), "geometry.cycles_per_revolution"),
        (lambda: OperatingPoint(load_pressure=-2 * BAR), "operating.load_pressure_bar"),
        (lambda: OperatingPoint(shaft_speed=0.0), "operating.shaft_speed_rpm"),
        (lambda: ValveParams(operating=OperatingPoint(sleeve_factor=7.0)), "operating.sleeve_factor"),
    ],
)
def test_bad_values_name_the_field_value_and_range(build, name):
    with pytest.raises(ParameterError) as err:
        build()
    text = str(err.value)
    assert name in text and ("range" in text or "allowed" in text or "whole" in text)


def test_error_shows_value_in_display_units():
    with pytest.raises(ParameterError, match=r"load_pressure_bar = -2 .*bar"):
        OperatingPoint(load_pressure=-2 * BAR)


def test_sleeve_factor_range_follows_porting_travel(thesis):
    top = thesis.geometry.max_sleeve_factor
    ValveParams(geometry=thesis.geometry, operating=OperatingPoint(sleeve_factor=top))
    with pytest.raises(ParameterError, match=f"{top:g}"):
        ValveParams(geometry=thesis.geometry, operating=OperatingPoint(sleeve_factor=top * 1.0001))


def test_overrides_convert_units_once(thesis):
    p = with_overrides(thesis, {"geometry.shaft_diameter_mm": 38.1, "circuit.pump_flow_lpm": 13.32,
                                "operating.shaft_speed_rpm": 3600})
    assert p.geometry.shaft_diameter == pytest.approx(0.0381)
    assert p.circuit.pump_flow == pytest.approx(13.32e-3 / 60)
    assert p.cycle_period == pytest.approx(1 / 120)
    assert p.geometry.porting_travel_per_cycle == pytest.approx(2 * thesis.geometry.porting_travel_per_cycle)


def test_unknown_override_and_preset_are_named(thesis):
    with pytest.raises(ParameterError, match="circuit.pump_flow'"):
        with_overrides(thesis, {"circuit.pump_flow": 1.0})
    with pytest.raises(ParameterError, match="'nope'.*omara1992"):
        preset("nope")


def test_listing_round_trips_through_overrides(thesis):
    listed = {name: value for name, value, _, _ in iter_parameters(thesis)}
    assert with_overrides(thesis, listed) == thesis


def test_an_override_the_plant_ignores_is_refused():
    from pwmctl.params import ParameterError, preset, with_overrides

    rig = preset("omara-rig")  # its pump flow is its drive's
    with pytest.raises(ParameterError, match="circuit.pump_flow_lpm = 13.0: has no effect"):
        with_overrides(rig, {"circuit.pump_flow_lpm": 13.0})
    shared = with_overrides(rig, {"drive.valve_on_pump_shaft": 1})
    with pytest.raises(ParameterError, match="operating.shaft_speed_rpm = 1500.0: has no effect"):
        with_overrides(shared, {"operating.shaft_speed_rpm": 1500.0})
    assert with_overrides(preset("omara1992"), {"circuit.pump_flow_lpm": 13.0}).circuit.pump_flow > 0


def test_map_refuses_non_finite_and_out_of_range_values(capsys):
    from pwmctl.cli import main
    from pwmctl.valve.studies import map_studies

    assert main(["map", "--out", "unused", "--relief-pressure-bar", "nan"]) == 2
    assert "argument --relief-pressure-bar: 'nan' is not a number; allowed: (0, 10000] bar" in capsys.readouterr().err
    assert main(["map", "--out", "unused", "--load-pressures-bar", "20,inf"]) == 2
    assert "argument --load-pressures-bar: 'inf' is infinite" in capsys.readouterr().err
    assert main(["map", "--out", "unused", "--shaft-speeds-rpm", "900,1e-300"]) == 2
    assert "1e-300 is outside the allowed range [1, 100000] rpm" in capsys.readouterr().err
    # The API checks each list against the parameter it sets (the message names the list and the index).
    with pytest.raises(ParameterError, match=r"shaft_speeds_rpm\[1\] = 1e-300 is outside the allowed range "
                       r"\[1, 100000\] rpm"):
        map_studies(ValveParams(), shaft_speeds=[900 * RPM, 1e-300 * RPM])
    with pytest.raises(ParameterError, match=r"positions = 100000 is not allowed; it must be a whole number in "
                       r"\[2, 1001\]"):
        map_studies(ValveParams(), positions=100000)


def test_an_estimator_on_the_pressure_alone_is_refused_from_a_controller_file(tmp_path, capsys):
    import json

    from controllers.kalman import KalmanFlowEstimator
    from controllers.model import load_linear_model
    from pwmctl.cli import main
    from pwmctl.closedloop.builtin import builtin_model

    model = load_linear_model(builtin_model("omara-rig"))
    est = KalmanFlowEstimator(model, sensors=("flow", "pressure"), flow_time_constant=0.02,
                              flow_variance=1e-12, pressure_variance=1e6)
    data = {"kind": "kalman", "params": {**est.params(), "sensors": ["pressure"]}}
    path = tmp_path / "kalman.json"
    path.write_text(json.dumps(data, default=list))
    assert main(["export", str(path), "--out", str(tmp_path / "c")]) == 2
    assert 'must include "flow"' in capsys.readouterr().err and not (tmp_path / "c").exists()


def test_errors_name_the_value_as_given_and_the_real_range():
    from pwmctl.params import ParameterError, preset, with_overrides

    thesis = preset("omara1992")
    with pytest.raises(ParameterError, match=r"operating.sleeve_factor = nan is not finite; allowed: \[0, 5.66"):
        with_overrides(thesis, {"operating.sleeve_factor": math.nan})
    with pytest.raises(ParameterError, match=r"circuit.bulk_modulus_bar = 1e\+308 is too large"):
        with_overrides(thesis, {"circuit.bulk_modulus_bar": 1e308})
    wide = with_overrides(thesis, {"geometry.shaft_diameter_mm": 38.1, "operating.sleeve_factor": 8.0})
    assert wide.operating.sleeve_factor == 8.0  # the real range follows the overridden geometry
