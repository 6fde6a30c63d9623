"""Sweeps and Monte Carlo: the schema, the draws, the executors (serial, local processes, Dask), Ctrl-C, summaries."""

import csv
import itertools
import json
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from pwmctl.cli import main
from pwmctl.closedloop import sweep as sweep_module
from pwmctl.closedloop.executors import run_sweep
from pwmctl.closedloop.rules import ScenarioError
from pwmctl.closedloop.runner import design_controller, run_scenario
from pwmctl.closedloop.scenario_file import load_scenario, scenario_from_dict, scenario_to_dict
from pwmctl.closedloop.sweep import SEED_STRIDE, flat_metrics, run_one, run_variant, sweep_payload, sweep_runs
from pwmctl.closedloop.sweep_spec import SweepCriteria

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
MC = SCENARIOS / "monte-carlo-robustness.toml"
MODEL = SCENARIOS / "models" / "omara-rig.json"


def small_monte_carlo(folder: Path, runs: int = 4, **replace: str) -> Path:
    """The shipped Monte Carlo, short: ``runs`` runs of 1.5 s with the step at 0.2 s, the needle range narrowed
    to the quick plants.

    (Near 0.71 mm^2 the full plant's periodic-steady-state search can take 15 s, and fail: see test_failed_run.)
    """
    (folder / "models").mkdir(parents=True, exist_ok=True)
    shutil.copy(MODEL, folder / "models" / "omara-rig.json")
    text = MC.read_text()
    for old, new in {"runs = 200": f"runs = {runs}", "duration_s = 3.0": "duration_s = 1.5",
                     "steps = [{ at_s = 0.5,": "steps = [{ at_s = 0.2,",
                     "low = 0.7\nhigh = 0.9": "low = 0.78\nhigh = 0.84", **replace}.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "mc.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def mc_file(tmp_path_factory):
    return small_monte_carlo(tmp_path_factory.mktemp("mc"))


@pytest.fixture(scope="module")
def serial(mc_file):
    return run_sweep(load_scenario(mc_file), workers=1)


def drop_timing(rows):
    return [{**r, "metrics": {k: v for k, v in r["metrics"].items() if k not in sweep_module.TIMING_METRICS}}
            for r in rows]


SWEEP_BASE = """\
name = "t"
duration_s = 1.0
seed = 5

[plant]
preset = "omara-rig"

[model]
file = "models/m.json"

[controller]
kind = "pi"

[reference]
initial_lpm = 4.5
steps = [{ at_s = 0.5, to_lpm = 5.5 }]
"""


def sweep_file(tmp_path, sweep_text, base=SWEEP_BASE, name="case.toml"):
    (tmp_path / "models").mkdir(exist_ok=True)
    (tmp_path / "models" / "m.json").write_text("{}")  # validation only looks for the file
    path = tmp_path / name
    path.write_text(base + sweep_text)
    return path


# --- schema and draws ------------------------------------------------------------------------------------------


def test_shipped_monte_carlo_says_what_it_specifies():
    s = load_scenario(MC)
    sw = s.sweep
    assert (sw.mode, sw.runs, sw.seed, sw.design, sw.noise_seeds) == ("monte-carlo", 200, 7, "nominal", "per-run")
    ranges = {p.name: (p.distribution, p.low, p.high) for p in sw.parameters}
    assert ranges == {"circuit.bulk_modulus_bar": ("uniform", 12000.0, 18000.0),
                      "circuit.discharge_coefficient": ("uniform", 0.6, 0.8),
                      "drive.displacement_cc_per_rev": ("uniform", 7.03, 7.77),
                      "load.needle_valve_area_mm2": ("uniform", 0.7, 0.9),
                      "sensors.flow.noise_std_lpm": ("uniform", 0.05, 0.2)}
    assert sw.spec == SweepCriteria(overshoot_pct=10.0, steady_state_error_pct=1.0, settles=True)
    assert s.controller.kind == "pi" and s.controller.feedback == "estimate"
    assert scenario_from_dict(scenario_to_dict(s), MC) == s


def test_monte_carlo_draws_are_deterministic_and_within_their_distributions(tmp_path):
    path = sweep_file(tmp_path, """
[sweep]
mode = "monte-carlo"
runs = 3000
seed = 11
[[sweep.parameters]]
name = "circuit.bulk_modulus_bar"
distribution = "uniform"
low = 12000.0
high = 18000.0
[[sweep.parameters]]
name = "circuit.discharge_coefficient"
distribution = "normal"
mean = 0.7
std = 0.05
low = 0.62
[[sweep.parameters]]
name = "sensors.flow.noise_std_lpm"
distribution = "lognormal"
median = 0.1
sigma = 0.4
""")
    s = load_scenario(path)
    runs = sweep_runs(s)
    assert runs == sweep_runs(load_scenario(path))  # deterministic
    assert [r.index for r in runs] == list(range(3000))
    assert [r.seed for r in runs] == [5 + SEED_STRIDE * i for i in range(3000)]
    beta, cd, noise = (np.array([r.parameters[n] for r in runs]) for n in
                       ("circuit.bulk_modulus_bar", "circuit.discharge_coefficient", "sensors.flow.noise_std_lpm"))
    assert beta.min() >= 12000.0 and beta.max() <= 18000.0
    assert cd.min() >= 0.62 and noise.min() > 0.0
    assert stats.kstest(beta, stats.uniform(12000.0, 6000.0).cdf).pvalue > 1e-3
    a = (0.62 - 0.7) / 0.05
    assert stats.kstest(cd, stats.truncnorm(a, np.inf, loc=0.7, scale=0.05).cdf).pvalue > 1e-3
    assert stats.kstest(noise, stats.lognorm(0.4, scale=0.1).cdf).pvalue > 1e-3
    # each parameter has its own stream: a shorter study is the start of a longer one
    data = scenario_to_dict(s)
    data["sweep"]["runs"] = 10
    assert sweep_runs(scenario_from_dict(data, path)) == runs[:10]
    data["sweep"]["noise_seeds"] = "common"
    assert {r.seed for r in sweep_runs(scenario_from_dict(data, path))} == {5}
    data["sweep"]["seed"] = 12
    assert sweep_runs(scenario_from_dict(data, path))[0].parameters != runs[0].parameters


def test_grid_is_the_cartesian_product(tmp_path):
    path = sweep_file(tmp_path, """
[sweep]
mode = "grid"
[[sweep.parameters]]
name = "load.needle_valve_area_mm2"
values = [0.7, 0.8, 0.9]
[[sweep.parameters]]
name = "circuit.bulk_modulus_bar"
low = 12000.0
high = 18000.0
count = 4
[[sweep.parameters]]
name = "geometry.cycles_per_revolution"
values = [2]
""")
    s = load_scenario(path)
    assert s.sweep.size == 12
    runs = sweep_runs(s)
    expected = list(itertools.product([0.7, 0.8, 0.9], [12000.0, 14000.0, 16000.0, 18000.0], [2.0]))
    got = [tuple(r.parameters.values()) for r in runs]
    assert got == expected
    assert [r.index for r in runs] == list(range(12))
    assert scenario_from_dict(scenario_to_dict(s), path) == s


def test_run_variant_applies_the_run(tmp_path):
    path = sweep_file(tmp_path, """
[sweep]
mode = "grid"
noise_seeds = "per-run"
[[sweep.parameters]]
name = "circuit.bulk_modulus_bar"
values = [13000.0, 14000.0]
[[sweep.parameters]]
name = "sensors.pressure.noise_std_bar"
values = [0.5]
""")
    s = load_scenario(path)
    run = sweep_runs(s)[1]
    v = run_variant(s, run)
    assert v.sweep is None and v.seed == 5 + SEED_STRIDE
    assert v.params.circuit.bulk_modulus == pytest.approx(14000.0e5)
    assert v.pressure_sensor.noise_std == pytest.approx(0.5e5)
    assert v.overrides == {"circuit.bulk_modulus_bar": 14000.0}


BAD = [
    ('[sweep]\nmode = "grid"\nfoo = 1\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n',
     ["unknown key sweep.foo", "allowed"]),
    ('[sweep]\nruns = 3\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n',
     ["missing key sweep.mode", '"grid", "monte-carlo"']),
    ('[sweep]\nmode = "random"\n', ['sweep.mode = "random"', '"grid", "monte-carlo"']),
    ('[sweep]\nmode = "grid"\n', ["missing key sweep.parameters"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 0\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "uniform"\nlow = 1.0\nhigh = 2.0\n', ["sweep.runs = 0", "[1, 10000]"]),
    ('[sweep]\nmode = "monte-carlo"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "uniform"\nlow = 1.0\nhigh = 2.0\n', ["sweep.runs", "missing", "monte-carlo"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_ba"\n'
     'distribution = "uniform"\nlow = 1.0\nhigh = 2.0\n',
     ['sweep.parameters[0].name = "circuit.bulk_modulus_ba"', 'did you mean "circuit.bulk_modulus_bar"',
      "pwmctl params --preset omara-rig"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "uniform"\nlow = 12000.0\n',
     ["missing key sweep.parameters[0].high", 'low, high for distribution = "uniform"']),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "uniform"\nlow = 18000.0\nhigh = 12000.0\n',
     ["sweep.parameters[0].high = 12000.0", "must be above low = 18000.0"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "normal"\nmean = 15000.0\nstd = 0.0\n', ["sweep.parameters[0].std = 0.0", "> 0"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "normal"\nmean = 15000.0\nstd = 1.0\nmedian = 3.0\n',
     ["unknown key sweep.parameters[0].median", 'for distribution = "normal"', "mean, std, low, high"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "beta"\n', ['sweep.parameters[0].distribution = "beta"', '"uniform", "normal", "lognormal"']),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'values = [1.0]\n', ["missing key sweep.parameters[0].distribution", 'mode = "monte-carlo"']),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\ndistribution = "uniform"\n'
     'low = 1.0\nhigh = 2.0\n', ['sweep.parameters[0].distribution = "uniform"', 'not allowed for mode = "grid"']),
    ('[sweep]\nmode = "grid"\nruns = 3\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n',
     ["sweep.runs = 3", 'not allowed for mode = "grid"']),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = []\n',
     ["sweep.parameters[0].values = []", "non-empty array of finite numbers"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0, 1.0]\n',
     ["sweep.parameters[0].values = [1.0, 1.0]", "must not repeat"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\nlow = 0.5\n',
     ["unknown key sweep.parameters[0].low", "for a grid axis with values"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nlow = 1.0\nhigh = 2.0\n',
     ["missing key sweep.parameters[0].count"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nlow = 1.0\nhigh = 2.0\n'
     'count = 200\n[[sweep.parameters]]\nname = "circuit.discharge_coefficient"\nlow = 0.6\nhigh = 0.8\n'
     "count = 51\n", ["sweep.parameters", "200 x 51 = 10200 runs", "at most 10000"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.discharge_coefficient"\nvalues = [0.7, 1.5]\n',
     ["sweep.parameters[0].values[1] = 1.5", "circuit.discharge_coefficient"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n'
     '[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [2.0]\n',
     ['sweep.parameters[1].name = "circuit.bulk_modulus_bar"', "repeats parameters[0].name"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 3\n[[sweep.parameters]]\nname = "geometry.cycles_per_revolution"\n'
     'distribution = "uniform"\nlow = 1.0\nhigh = 3.0\n',
     ['sweep.parameters[0].name = "geometry.cycles_per_revolution"', "integer parameter", 'mode = "grid"']),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "operating.shaft_speed_rpm"\nvalues = [1700.0]\n',
     ['sweep.parameters[0].name = "operating.shaft_speed_rpm"', "PWM cycle period", "cannot be swept"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "sensors.flow.noise"\nvalues = [0.1]\n',
     ['sweep.parameters[0].name = "sensors.flow.noise"', '"sensors.flow.noise_std_lpm"']),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n'
     "[sweep.spec]\novershoot = 5.0\n", ["unknown key sweep.spec.overshoot", "overshoot_pct"]),
    ('[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [1.0]\n'
     "[sweep.spec]\nsettles = 1\n", ["sweep.spec.settles = 1", "true or false"]),
    ('[sweep]\nmode = "monte-carlo"\nruns = 4\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\n'
     'distribution = "normal"\nmean = 15000.0\nstd = 10.0\nlow = 20000.0\n',
     ["sweep.parameters[0].low = 20000.0", "less than 1e-6"]),
]


@pytest.mark.parametrize("text, fragments", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_sweep_input_names_file_key_value_and_what_is_allowed(tmp_path, text, fragments):
    path = sweep_file(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ")
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_step_criteria_need_a_reference_step(tmp_path):
    base = SWEEP_BASE.replace("steps = [{ at_s = 0.5, to_lpm = 5.5 }]\n", "")
    grid = '[sweep]\nmode = "grid"\n[[sweep.parameters]]\nname = "circuit.bulk_modulus_bar"\nvalues = [14000.0]\n'
    s = load_scenario(sweep_file(tmp_path, grid, base=base))
    assert s.sweep.spec == SweepCriteria(steady_state_error_pct=1.0)  # the default without a step
    with pytest.raises(ScenarioError, match=r"sweep\.spec\.overshoot_pct = 10\.0: needs a reference step"):
        load_scenario(sweep_file(tmp_path, grid + "[sweep.spec]\novershoot_pct = 10.0\n", base=base))


# --- executors -------------------------------------------------------------------------------------------------


def test_serial_sweep_runs_every_run(serial):
    assert serial.requested == serial.completed == 4 and not serial.interrupted and serial.failed == 0
    assert [r["index"] for r in serial.rows] == [0, 1, 2, 3]
    for row, run in zip(serial.rows, serial.runs):
        assert row["parameters"] == run.parameters and row["seed"] == run.seed and row["status"] == "ok"
        m = row["metrics"]
        assert m["constraint_violations"] == 0 and 0.5 < m["efficiency"] < 1.0
    assert len({r["metrics"]["iae"] for r in serial.rows}) == 4  # different plants, different noise
    assert serial.design["kind"] == "estimated" and serial.design["tuning"]["method"] == "ms-constrained"


def test_a_sweep_run_is_the_scenarios_closed_loop(serial):
    """Run k of a nominal-design sweep is run_scenario of run k's scenario with the nominal design."""
    s = serial.scenario
    run = serial.runs[2]
    direct = run_scenario(run_variant(s, run), design=design_controller(s))
    row = serial.rows[2]["metrics"]
    # The row adds the loop's margins on the run's plant (test_each_run_carries_the_loop_margins_on_its_own_plant).
    assert flat_metrics({**direct.metrics, "tuning": None}) == {k: v for k, v in row.items()
                                                                 if not k.startswith("loop_")}


def test_local_processes_give_the_serial_rows_bit_for_bit(mc_file, serial):
    local = run_sweep(load_scenario(mc_file), workers=2)
    assert local.executor == "local processes (2 workers)"
    assert drop_timing(local.rows) == drop_timing(serial.rows)


def test_dask_local_cluster_gives_the_local_rows(mc_file, serial):
    import distributed  # in the test extra: CI must run this, not skip it
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        result = run_sweep(load_scenario(mc_file), scheduler=cluster.scheduler_address)
        assert result.executor.startswith(f"dask ({cluster.scheduler_address}, 2 workers")
        assert drop_timing(result.rows) == drop_timing(serial.rows)
        with distributed.Client(cluster) as client:  # a Client works too, and stays open
            again = run_sweep(load_scenario(mc_file), scheduler=client)
            assert client.status == "running"
        assert drop_timing(again.rows) == drop_timing(serial.rows)


def test_unreachable_scheduler_is_one_clear_error(mc_file):
    pytest.importorskip("distributed")
    with pytest.raises(ConnectionError, match=r"cannot reach the Dask scheduler at tcp://127\.0\.0\.1:9 "):
        run_sweep(load_scenario(mc_file), scheduler="tcp://127.0.0.1:9", connect_timeout=1.0)


def test_workers_must_be_sensible(mc_file):
    from pwmctl.params import ParameterError

    s = load_scenario(mc_file)
    with pytest.raises(ParameterError, match="workers = 0"):
        run_sweep(s, workers=0)
    with pytest.raises(ParameterError, match="only for local processes"):
        run_sweep(s, workers=2, scheduler="tcp://127.0.0.1:9")
    with pytest.raises(ParameterError, match=r"has no \[sweep\] table"):
        run_sweep(load_scenario(SCENARIOS / "setpoint-step.toml"))


class Interrupt:
    """A progress callback that raises KeyboardInterrupt once ``after`` runs have finished."""

    def __init__(self, after):
        self.after, self.raised_at = after, None

    def __call__(self, done, total):
        if done >= self.after and self.raised_at is None:
            self.raised_at = time.perf_counter()
            raise KeyboardInterrupt


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_keeps_the_finished_runs_and_stops_promptly(tmp_path, workers):
    path = small_monte_carlo(tmp_path, runs=10)
    interrupt = Interrupt(after=2)
    result = run_sweep(load_scenario(path), workers=workers, progress=interrupt)
    stopped = time.perf_counter() - interrupt.raised_at
    assert result.interrupted and result.requested == 10 and result.completed == 2
    assert stopped < 3.0  # pending runs cancelled, running ones not waited for
    assert all(r["status"] == "ok" for r in result.rows)
    assert result.summary()["interrupted"] is True
    files = result.write(tmp_path / "out")
    assert sorted(f.name for f in files) == ["report.html", "sweep.csv", "sweep.json", "sweep_histograms.png",
                                             "sweep_scatter.png"]
    page = (tmp_path / "out" / "report.html").read_text()
    assert 'data-table="robustness"' in page and page.count("data-figure=") == 2
    assert "http://" not in page and "https://" not in page
    with open(tmp_path / "out" / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["index"]) for r in rows] == [row["index"] for row in result.rows]
    data = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert data["interrupted"] is True and data["completed"] == 2 and data["requested"] == 10


def test_failed_run_is_a_row_and_the_sweep_goes_on(tmp_path, monkeypatch):
    from pwmctl.closedloop import runner
    from pwmctl.valve.simulate import SimulationError

    (tmp_path / "models").mkdir()
    shutil.copy(MODEL, tmp_path / "models" / "omara-rig.json")
    base = SWEEP_BASE.replace("models/m.json", "models/omara-rig.json")
    path = sweep_file(tmp_path, """
[sweep]
mode = "grid"
[[sweep.parameters]]
name = "drive.displacement_cc_per_rev"
values = [7.4, 0.5, 7.3]
""", base=base)
    real = runner.run_scenario

    def flaky(scenario, **kw):  # a solver failure on one plant
        if abs(scenario.overrides["drive.displacement_cc_per_rev"] - 7.3) < 1e-12:
            raise SimulationError("the full plant failed (step size collapsed)")
        return real(scenario, **kw)

    monkeypatch.setattr(runner, "run_scenario", flaky)
    result = run_sweep(load_scenario(path), workers=1)
    assert result.completed == 3 and result.failed == 2 and not result.interrupted
    ok, tiny, broken = result.rows
    assert ok["status"] == "ok" and ok["metrics"]["iae"] > 0
    # 0.5 cc/rev at 1800 rpm pumps 0.9 L/min: the 4.5 L/min start is out of reach
    assert tiny["status"] == "failed" and tiny["metrics"] == {}
    assert tiny["error"].startswith("ScenarioError: ") and "reference.initial_lpm = 4.5" in tiny["error"]
    assert broken["error"] == "SimulationError: the full plant failed (step size collapsed)"
    s = result.summary()
    assert s["failed"] == 2 and s["metrics"]["iae"]["count"] == 1
    assert s["robustness"]["all"]["of"] == 3  # a failed run meets nothing
    assert [f["index"] for f in s["failures"]] == [1, 2]
    tables = result.summary_tables()
    assert [f["run"] for f in tables["failures"]] == [1, 2]
    result.write_csv(tmp_path / "sweep.csv")
    with open(tmp_path / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "failed", "failed"]
    assert rows[1]["iae"] == "" and rows[1]["meets_spec"] == "false" and "initial_lpm" in rows[1]["error"]


def test_run_one_takes_a_file_or_a_payload(mc_file, serial):
    s = load_scenario(mc_file)
    run = serial.runs[0]
    from pwmctl.closedloop.sweep import design_payload

    design = design_payload(design_controller(s), s)
    by_payload = run_one(sweep_payload(s), run, design)
    by_file = run_one(str(mc_file), run.to_dict(), design)
    assert by_payload.pop("wall_time_s") > 0 and by_file.pop("wall_time_s") > 0
    assert by_payload == by_file == serial.rows[0]


def test_a_worker_without_the_model_file_uses_the_shipped_bytes(mc_file, serial, tmp_path):
    s = load_scenario(mc_file)
    payload = sweep_payload(s)
    payload["scenario"]["model"]["file"] = str(tmp_path / "elsewhere" / "omara-rig.json")  # not on this worker
    from pwmctl.closedloop.sweep import design_payload

    row = run_one(payload, serial.runs[1], design_payload(design_controller(s), s))
    row.pop("wall_time_s")
    assert row == serial.rows[1]


# --- summaries and files ---------------------------------------------------------------------------------------


def test_summary_statistics_match_numpy_on_the_rows(serial):
    s = serial.summary()
    assert (s["requested"], s["completed"], s["failed"], s["interrupted"]) == (4, 4, 0, False)
    for name in ("overshoot_pct", "iae", "efficiency", "load_flow_ripple_lpm", "rise_time_s"):
        values = np.array([r["metrics"][name] for r in serial.rows])
        m = s["metrics"][name]
        assert m["count"] == 4 and m["missing"] == 0
        assert m["mean"] == pytest.approx(values.mean(), rel=1e-12)
        assert m["std"] == pytest.approx(values.std(ddof=1), rel=1e-12)
        assert (m["min"], m["max"]) == (values.min(), values.max())
        assert [m["p5"], m["p50"], m["p95"]] == pytest.approx(np.percentile(values, [5, 50, 95]), rel=1e-12)
        worst = int(np.argmin(values) if name == "efficiency" else np.argmax(values))
        assert m["worst"]["index"] == worst and m["worst"]["parameters"] == serial.rows[worst]["parameters"]


def test_robustness_fraction_against_a_hand_count(serial):
    over = [r["metrics"]["overshoot_pct"] for r in serial.rows]
    sse = [r["metrics"]["steady_state_error_pct"] for r in serial.rows]
    limits = SweepCriteria(overshoot_pct=float(np.median(over)), steady_state_error_pct=float(np.median(sse)))
    s = serial.summary(limits)
    by_hand = sum(1 for o, e in zip(over, sse) if o <= np.median(over) and e <= np.median(sse))
    assert s["robustness"]["all"]["met"] == by_hand and s["robustness"]["all"]["fraction"] == by_hand / 4
    assert s["robustness"]["overshoot_pct"]["met"] == sum(o <= np.median(over) for o in over)
    # the shipped spec asks the flow to settle (into the 2 % band by the run's end, and to stay there)
    settled = sum(r["metrics"]["settling_time_s"] is not None for r in serial.rows)
    assert serial.summary()["robustness"]["settles"]["met"] == settled
    assert not math.isnan(serial.summary()["robustness"]["all"]["fraction"])


def test_worst_settling_is_a_run_that_never_settled(serial):
    m = serial.summary()["metrics"]["settling_time_s"]
    never = [r["index"] for r in serial.rows if r["metrics"]["settling_time_s"] is None]
    if never:
        assert m["worst"]["index"] == never[0] and m["worst"]["value"] is None
        assert m["missing"] == len(never)


def test_write_gives_csv_json_and_figures(serial, tmp_path):
    files = serial.write(tmp_path / "out")
    assert {f.name for f in files} == {"report.html", "sweep.csv", "sweep.json", "sweep_histograms.png",
                                       "sweep_scatter.png"}
    with open(tmp_path / "out" / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    for row, ours in zip(rows, serial.rows):
        assert float(row["iae"]) == ours["metrics"]["iae"]  # exact text
        assert float(row["circuit.bulk_modulus_bar"]) == ours["parameters"]["circuit.bulk_modulus_bar"]
    data = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert data["interrupted"] is False and data["summary"]["completed"] == 4
    assert data["scenario"]["sweep"]["runs"] == 4 and data["scenario"]["name"] == "monte-carlo-robustness"
    assert data["summary"]["spec"] == {"overshoot_pct": 10.0, "steady_state_error_pct": 1.0, "settles": True}
    assert data["nominal_design"]["kind"] == "estimated"
    for f in files:
        if f.suffix == ".png":
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    figures = serial.figures()
    assert set(figures) == {"sweep_histograms", "sweep_scatter"}
    tables = serial.summary_tables()
    assert set(tables) == {"runs", "robustness", "statistics", "worst_cases", "failures"}
    assert tables["robustness"][-1]["criterion"] == "all criteria"
    assert {r["metric"] for r in tables["statistics"]} >= {"overshoot_pct", "iae", "efficiency"}


# --- the command -----------------------------------------------------------------------------------------------


def test_cli_runs_a_sweep_and_writes_it(mc_file, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["run", str(mc_file), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    line = capsys.readouterr().out
    assert line.startswith("monte-carlo-robustness: 4/4 runs (0 failed)") and "wrote 5 files" in line
    with open(out / "sweep.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 4


def test_cli_ctrl_c_writes_what_finished_and_exits_130(mc_file, tmp_path, monkeypatch, capsys):
    from pwmctl.cli import loop_commands

    class Bar(Interrupt):
        def __init__(self, label, enabled=True):
            super().__init__(after=1)
            self.enabled, self.tty = enabled, False

        def start_sweep(self, runs, parallel, executor, simulated_s):  # what the sweep asks for: not shown here
            pass

    monkeypatch.setattr(loop_commands, "_Progress", Bar)
    out = tmp_path / "partial"
    assert main(["run", str(mc_file), "--out", str(out), "--workers", "1"]) == 130
    err = capsys.readouterr().err
    assert "interrupted: kept the 1 of 4 runs that had finished, written to" in err
    with open(out / "sweep.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 1
    assert json.loads((out / "sweep.json").read_text())["interrupted"] is True


def test_cli_scheduler_errors_are_one_line(mc_file, tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    assert main(["run", str(mc_file), "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'pwmctl[dask]'" in err and "tcp://127.0.0.1:9" in err
    monkeypatch.undo()
    assert main(["run", str(mc_file), "--workers", "0"]) == 2
    assert "argument --workers: 0 is outside the allowed range [1, 1024]" in capsys.readouterr().err
    assert main(["run", str(mc_file), "--workers", "2", "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "--workers is for local processes" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_ctrl_c_before_the_first_run_finished(mc_file, tmp_path, monkeypatch, capsys):
    from pwmctl.cli import loop_commands

    result = run_sweep(load_scenario(mc_file), workers=2, progress=Interrupt(after=0))
    assert result.interrupted and result.completed == 0 and result.requested == 4
    assert result.summary()["robustness"]["all"]["fraction"] is None
    assert len(result.write(tmp_path / "empty")) == 5  # the API still writes (empty) files, the report too

    class Bar(Interrupt):
        def __init__(self, label, enabled=True):
            super().__init__(after=0)
            self.enabled, self.tty = enabled, False

        def start_sweep(self, runs, parallel, executor, simulated_s):  # what the sweep asks for: not shown here
            pass

    monkeypatch.setattr(loop_commands, "_Progress", Bar)
    assert main(["run", str(mc_file), "--out", str(tmp_path / "none"), "--workers", "1"]) == 130
    assert "nothing written" in capsys.readouterr().err and not (tmp_path / "none").exists()


def test_a_script_without_a_main_guard_is_told_so_not_counted_as_failed_plants(tmp_path):
    """The workers import the calling script; without the guard they die. That is the executor's failure."""
    import subprocess
    import sys

    path = small_monte_carlo(tmp_path, runs=2)
    script = tmp_path / "study.py"
    script.write_text("from pwmctl.closedloop.executors import run_sweep\n"
                      f"result = run_sweep({str(path)!r}, workers=2)\n"
                      "print('summary', result.summary()['failed'])\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert done.returncode != 0
    assert "summary" not in done.stdout  # no result with every run counted as failed
    assert "ExecutorError" in done.stderr and 'if __name__ == "__main__":' in done.stderr


def test_cli_a_study_whose_every_run_failed_exits_nonzero(mc_file, monkeypatch, capsys):
    from pwmctl.closedloop import runner
    from pwmctl.params import ParameterError

    def failing(scenario, **kwargs):
        raise ParameterError("no periodic state for this plant")

    monkeypatch.setattr(runner, "run_scenario", failing)
    assert main(["run", str(mc_file), "--workers", "1", "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "4/4 runs (4 failed)" in captured.out
    assert "every one of the 4 runs failed" in captured.err and "no periodic state" in captured.err


def test_each_run_carries_the_loop_margins_on_its_own_plant(serial):
    """A robustness study of a controller is half a study without its margins on each plant."""
    from controllers.base import block_from_dict
    from pwmctl.closedloop.loop_analysis import margins_on_plant
    from pwmctl.closedloop.runner import design_controller

    keys = ("loop_gain_margin_db", "loop_phase_margin_deg", "loop_delay_margin_s", "loop_max_sensitivity")
    for row in serial.rows:
        assert all(row["metrics"][k] is not None for k in keys), row["metrics"]
        assert row["metrics"]["loop_gain_margin_db"] > 6 and 1.0 < row["metrics"]["loop_max_sensitivity"] < 2.0
    # The margins differ from plant to plant, and the summary's worst case is the smallest margin, the largest Ms.
    gms = [row["metrics"]["loop_gain_margin_db"] for row in serial.rows]
    assert np.ptp(gms) > 0.01
    s = serial.summary()["metrics"]
    assert s["loop_gain_margin_db"]["worst"]["value"] == pytest.approx(min(gms))
    assert s["loop_max_sensitivity"]["worst"]["value"] == pytest.approx(
        max(row["metrics"]["loop_max_sensitivity"] for row in serial.rows))
    # One run again, by hand: the nominal design on that run's plant, settled where the run started.
    run = serial.rows[0]
    variant = run_variant(serial.scenario, serial.runs[0])
    law = block_from_dict(design_controller(serial.scenario).controller.to_dict())
    from pwmctl.closedloop.runner import initial_point

    point = initial_point(variant, design_controller(serial.scenario).model)
    again = margins_on_plant(law, variant.params, point.command, sensor_time_constant=variant.flow_sensor.time_constant)
    assert again["gain_margin_db"] == pytest.approx(run["metrics"]["loop_gain_margin_db"], rel=1e-9)


def test_a_sweep_says_what_it_asks_for_and_its_cost_at_the_first_run(mc_file, tmp_path, capsys):
    """In a log too: before the first run what it asks for, at the first finished run the whole sweep's time."""
    assert main(["run", str(mc_file), "--workers", "1"]) == 0
    err = capsys.readouterr().err.splitlines()
    start = next(i for i, line in enumerate(err) if "runs of 1.5 s simulated, 1 at a time on serial" in line)
    first = next(i for i, line in enumerate(err) if "the first run took" in line)
    assert start < first and re.search(r"about [\d.]+ (s|min|h) for all 4 runs \(4 waves of 1\)", err[first]), err


def test_a_sweep_that_would_simulate_beyond_a_day_is_refused(mc_file, tmp_path):
    text = mc_file.read_text().replace("runs = 4", "runs = 400").replace("duration_s = 1.5", "duration_s = 600.0")
    path = tmp_path / "huge.toml"
    path.write_text(text)
    shutil.copytree(mc_file.parent / "models", tmp_path / "models")
    with pytest.raises(ScenarioError, match=r"sweep = \"400 runs\": of duration_s = 600.0 simulate 2.4e\+05 s of "
                       r"plant time; a sweep may simulate at most 200000 s"):
        load_scenario(path)


def test_a_sweep_runs_the_nmpc_designed_on_the_nominal_plant(tmp_path):
    """The NMPC goes through the sweep's plain-data design like any controller, and its linear view settles."""
    path = small_monte_carlo(tmp_path, runs=2, **{'kind = "pi"': 'kind = "nmpc"',
                                                  'feedback = "estimate"': 'feedback = "measurement"'})
    result = run_sweep(load_scenario(path), workers=1)
    assert result.completed == 2 and result.failed == 0
    assert result.design["kind"] == "nmpc"
    for row in result.rows:
        m = row["metrics"]
        assert row["status"] == "ok" and m["constraint_violations"] == 0
        assert m["loop_phase_margin_deg"] is not None  # the margins of its linear view on the run's plant
        assert m["solve_time_median_ms"] < 20.0
