from threadpoolctl import threadpool_info

from pwmctl.threads import single_threaded_blas


def _blas_threads():
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def test_blas_runs_single_threaded_inside_and_is_restored_after():
    import numpy  # noqa: F401  (loads the BLAS)

    before = _blas_threads()
    inside = single_threaded_blas(_blas_threads)()
    assert inside and all(n == 1 for n in inside)
    assert _blas_threads() == before


def test_the_heavy_entry_points_run_single_threaded():
    from pwmctl.closedloop.loop_analysis import analyze_loop
    from pwmctl.closedloop.runner import design_controller, run_scenario
    from pwmctl.closedloop.sweep import run_one
    from pwmctl.identify.pipeline import identify
    from pwmctl.rig.plant import accumulator_study

    for func in (identify, run_scenario, design_controller, run_one, analyze_loop, accumulator_study):
        assert getattr(func, "__wrapped__", None) is not None, func.__qualname__
