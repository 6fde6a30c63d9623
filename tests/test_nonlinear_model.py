"""The nonlinear cycle-averaged model (issue 15, item 2): its table, its steady states, its file entry."""

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from controllers.nonlinear_model import NonlinearModel, load_nonlinear_model
from pwmctl.identify.experiments import settle_point
from pwmctl.params import BAR, LPM, MM, ParameterError, preset
from pwmctl.rig.plant import delivered_flow
from pwmctl.valve.simulate import SolverOptions

SHIPPED = Path(__file__).parents[1] / "scenarios" / "models" / "omara-rig.json"


@pytest.fixture(scope="module")
def model():
    return load_nonlinear_model(SHIPPED)


def test_the_table_interpolates_the_thesis_model_between_its_points(model):
    """Eq. 3.22 averaged over a cycle, at points off the grid: within 0.5 % of the pump flow."""
    rig = preset("omara-rig")
    rng = np.random.default_rng(5)
    tight = SolverOptions(rtol=1e-6, atol=1e-3)
    for _ in range(8):
        x = rng.uniform(1 * MM, rig.full_stroke - 1 * MM)
        pa = rng.uniform(40, 300) * BAR
        exact = delivered_flow(rig, x, pa, tight)
        assert model.delivered_flow(x, pa) == pytest.approx(exact, abs=0.005 * 13.32 * LPM)


def test_the_delivered_flow_falls_as_the_sleeve_opens_the_bleed(model):
    x = np.linspace(0.5 * MM, model.stroke - 0.5 * MM, 30)
    for pa in (50 * BAR, 150 * BAR):
        q = np.array([model.delivered_flow(v, pa) for v in x])
        assert np.all(np.diff(q) < 0)


def test_its_steady_state_is_the_switched_plants(model):
    """At three sleeve positions the model's rest flow and pressure are the switched plant's settled ones."""
    rig = preset("omara-rig")
    for factor in (2.5, 3.5, 4.5):
        x = factor * rig.geometry.diamond_diagonal / 2
        point = settle_point(rig, x, settle=6.0)
        z = model.steady_state(x)
        assert z[3] * LPM == pytest.approx(point.load_flow, rel=0.01)
        assert z[2] * BAR == pytest.approx(point.load_pressure, rel=0.02)


def test_a_state_at_rest_stays_at_rest(model):
    """One discrete step from a steady state: no drift, and the mean load flow is the delivered flow."""
    z = model.steady_state(model.command0)
    z_next, flow = model.step_function(z, model.command0 / MM, model.parameters())
    assert np.asarray(z_next).ravel() == pytest.approx(z, rel=1e-7, abs=1e-9)
    delivered = model.delivered_flow(model.command0, z[2] * BAR)
    assert float(flow) * LPM == pytest.approx(delivered, rel=1e-7)


def test_a_needle_opening_lowers_the_pressure_and_raises_the_flow(model):
    """The load-disturbance plant: needle 0.8 -> 1.0 mm^2 at a fixed sleeve (88 -> about 55 bar)."""
    x = model.command0
    before = model.steady_state(x)
    after = model.steady_state(x, needle_area=1.0e-6)
    assert after[2] < 0.8 * before[2]
    assert after[3] > before[3]
    z, y = model.simulate(np.full(600, x), before, model.parameters(needle_area=1.0e-6))
    assert z[-1] == pytest.approx(after, rel=2e-3, abs=1e-6)
    # The mean load flow settles where the delivered flow meets the opened needle.
    assert y[-1] == pytest.approx(after[3] * LPM, rel=2e-3)


def test_the_servo_moves_the_sleeve_within_its_force_limit(model):
    """From rest, a sleeve pushed by at most F travels at most F/(2m) t^2: with 1 N on 0.1 kg, 1.39 mm a sample.

    Without the limit the position loop (40 Hz) covers most of a 10 mm step in one sample; the nominal 60 N
    model does (the bound there is 83 mm), and both end at the command.
    """
    z0 = model.steady_state(model.command0)
    weak = dataclasses.replace(model, force_limit=1.0)
    for m, bound in ((weak, 0.5 * 1.0 / model.mass * model.sample_time**2), (model, None)):
        z, _ = m.simulate(np.full(200, model.command0 - 10 * MM), z0)
        travelled = abs(z[0, 0] - z0[0]) * MM
        if bound is not None:
            assert travelled <= bound * 1.02
        else:
            assert travelled > 5 * MM
        assert z[-1, 0] * MM == pytest.approx(model.command0 - 10 * MM, abs=0.01 * MM)


def test_the_file_entry_round_trips_and_bad_values_are_named(model):
    data = model.to_dict()
    again = NonlinearModel.from_dict(json.loads(json.dumps(data)))
    assert again.flow == pytest.approx(model.flow)
    assert again.delivered_flow(model.command0, 80 * BAR) == model.delivered_flow(model.command0, 80 * BAR)
    for path, value, words in ((("sleeve", "mass_kg"), -1.0, "sleeve.mass_kg"),
                               (("load", "inertance_kg_per_m4"), math.nan, "load.inertance_kg_per_m4"),
                               (("substeps",), 0, "substeps"),
                               (("load_pressure_bar",), [3.0, 2.0, 1.0, 0.5], "load_pressure_bar")):
        bad = copy.deepcopy(data)
        target = bad
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        with pytest.raises(ParameterError, match=words.replace(".", r"\.")):
            NonlinearModel.from_dict(bad, "m.json")
    bad = copy.deepcopy(data)
    bad["delivered_flow_lpm"] = bad["delivered_flow_lpm"][:-1]
    with pytest.raises(ParameterError, match="delivered_flow_lpm"):
        NonlinearModel.from_dict(bad, "m.json")
    del bad["sleeve"]
    with pytest.raises(ParameterError, match="incomplete.*sleeve"):
        NonlinearModel.from_dict(bad, "m.json")


def test_a_model_file_without_it_says_how_to_get_one(tmp_path):
    data = json.loads(SHIPPED.read_text())
    del data["nonlinear_model"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ParameterError, match="no nonlinear_model.*pwmctl identify"):
        load_nonlinear_model(path)
