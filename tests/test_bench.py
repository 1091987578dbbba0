"""The benchmark commands and the parallel evaluator, run for real on small settings."""

import json

import numpy as np
from conftest import DATASETS

from workbench import bench, suite
from workbench.cli import main
from workbench.fit import fit, objective_for
from workbench.parallel import EvaluatorPool
from workbench.scene import load_scene


def test_starts_are_uniform_inside_the_bounds_and_repeatable():
    ps = load_scene(DATASETS / "facade").parameters
    a, b = suite.starts(ps, 50, seed=3), suite.starts(ps, 50, seed=3)
    np.testing.assert_array_equal(a, b)
    assert (a >= ps.lower).all() and (a <= ps.upper).all()
    assert (a.std(0)[ps.free] > 0.15 * (ps.upper - ps.lower)[ps.free]).all()


def test_pool_energies_equal_sequential_and_gd_is_unchanged():
    scene = load_scene(DATASETS / "three_blocks")
    obj = objective_for(scene)
    ps = obj.params
    thetas = [ps.from_unit(u) for u in np.random.default_rng(1).random((5, len(ps.names)))]
    seq = np.array([obj.energy(t) for t in thetas])
    with EvaluatorPool(obj, 2) as pool:
        obj.pool = pool
        par = obj.energies(thetas)
        coarse = obj.scaled(0.5).energies(thetas)
        obj.pool = None
    np.testing.assert_allclose(par, seq, rtol=1e-12)
    np.testing.assert_allclose(coarse, [obj.scaled(0.5).energy(t) for t in thetas], rtol=1e-12)
    one = fit(scene, "gd", max_iter=3)
    two = fit(scene, "gd", max_iter=3, workers=2)
    np.testing.assert_allclose(one.theta, two.theta, rtol=1e-12)
    assert two.evaluations == one.evaluations


def test_bench_suite_cli_writes_the_documented_json(tmp_path):
    out = tmp_path / "suite.json"
    rc = main(["bench", "suite", "silo", "--trials", "2", "--methods", "robust,gd", "--workers", "2",
               "--repeat", "2", "--json", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    row = doc["scenes"]["silo"]
    assert set(row) >= {"success_rate", "median_error_pct", "median_seconds", "median_renders"}
    assert row["success_rate"] == 1.0 and row["median_error_pct"] < 1.0  # the default searcher works
    assert "silo" in doc["baseline"]["gd"]
    sp = doc["speed"]["silo"]
    assert set(sp) >= {"evals_per_s", "ms_per_derive", "ms_per_render", "ms_per_energy"}
    assert sp["speedup_vs_paper_way"] > 1
    assert doc["machine"]["cores"] >= 1
    assert main(["bench", "suite", "nowhere"]) == 1


def test_scaling_grows_with_image_size_and_terminals():
    doc = bench.scaling(DATASETS / "facade" / "scene.toml", n=1, sizes=(0.25, 1.0), grids=((1, 2), (6, 8)))
    assert list(doc["image_size"]) == ["160x120", "640x480"]
    counts = [int(k) for k in doc["terminals"]]
    assert counts[1] > 5 * counts[0]
    assert all(r["ms_per_eval"] > 0 for r in doc["terminals"].values())
    assert "| terminals |" in bench.scaling_tables(doc)


def test_bench_speed_table(capsys):
    assert main(["bench", "speed", "three_blocks", "--repeat", "2"]) == 0
    out = capsys.readouterr().out
    assert "| three_blocks |" in out and "speedup_vs_paper_way" in out


def test_bench_suite_fit_view_starts_from_a_wrong_camera_and_reports_the_view_error(tmp_path):
    out = tmp_path / "suite.json"
    rc = main(["bench", "suite", "three_blocks", "--trials", "2", "--methods", "cmaes", "--workers", "2",
               "--repeat", "1", "--fit-view", "yaw,pitch", "--view-offset", "4", "--json", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["settings"]["fit_view"] == ["yaw", "pitch"] and doc["settings"]["view_offset"] == 4.0
    row = doc["scenes"]["three_blocks"]
    assert row["success_rate"] == 1.0, row
    assert row["median_view_start_axis_deg"] > 1.5 and row["median_view_axis_deg"] < 0.5, row
    assert row["median_view_yfov_deg"] < 1e-9  # not estimated, not moved
