"""The benchmark commands and the parallel evaluator, run for real on small settings."""

import json
import os

import numpy as np
import pytest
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
    half = obj.scaled(0.5)  # a pool built from an already scaled problem scales it once, not twice
    with EvaluatorPool(half, 2) as pool:
        half.pool = pool
        np.testing.assert_allclose(half.energies(thetas), [obj.scaled(0.5).energy(t) for t in thetas], rtol=1e-12)
        half.pool = None
    one = fit(scene, "gd", max_iter=3, gradient="fd")  # the paper's stencil runs in the pool
    two = fit(scene, "gd", max_iter=3, workers=2, gradient="fd")
    np.testing.assert_allclose(one.theta, two.theta, rtol=1e-12)
    assert two.evaluations == one.evaluations


def test_bench_suite_cli_writes_the_documented_json(tmp_path, capsys):
    out = tmp_path / "suite.json"
    rc = main(["bench", "suite", "silo", "--trials", "2", "--methods", "robust,gd,gd-fd", "--workers", "2",
               "--repeat", "2", "--json", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    row = doc["scenes"]["silo"]
    assert set(row) >= {"success_rate", "median_error_pct", "median_seconds", "median_renders"}
    assert row["success_rate"] == 1.0 and row["median_error_pct"] < 1.0  # the default searcher works
    assert "silo" in doc["baseline"]["gd"]
    assert doc["baseline"]["gd-fd"]["silo"]["trials"] == 2  # gd on the paper's one-sided differences
    sp = doc["speed"]["silo"]
    assert sp["gradient_speedup"] == pytest.approx(sp["ms_per_fd_gradient"] / sp["ms_per_gradient"])
    assert sp["ms_per_gradient_supersample4"] > 0
    assert sp["terminals"] == len(load_scene(DATASETS / "silo").grammar.derive().visible)
    assert sp["evals_per_s"] == pytest.approx(1e3 / sp["ms_per_eval"])
    assert doc["machine"]["cores"] == os.cpu_count()
    capsys.readouterr()
    assert main(["bench", "suite", "nowhere"]) == 1
    assert "nowhere: no such scene" in capsys.readouterr().err
    assert main(["bench", "suite", "silo", "--methods", "robust,gdx"]) == 1
    assert "unknown method 'gdx'" in capsys.readouterr().err


def test_scaling_grids_have_the_terminal_counts_worked_out_by_hand():
    grids = ((1, 2), (3, 4), (6, 8))
    doc = bench.scaling(DATASETS / "facade" / "scene.toml", n=1, sizes=(0.25, 1.0), grids=grids)
    assert list(doc["image_size"]) == ["160x120", "640x480"]
    # facade.width = bays × tile leaves room for bays − 1 window columns (the wall pane margin),
    # each 5 terminals, plus two side walls per floor; the height is exactly floors × floor.height
    assert [int(k) for k in doc["terminals"]] == [f * (2 + 5 * (b - 1)) for f, b in grids]
    table = bench.scaling_tables(doc)
    for k, row in doc["terminals"].items():
        assert f"| {k} | {row['ms_per_derive']:.2f} | {row['ms_per_triangles']:.2f} |" in table


def test_bench_speed_table_reports_the_json(tmp_path, capsys):
    out = tmp_path / "speed.json"
    assert main(["bench", "speed", "three_blocks", "--repeat", "2", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["speed"]["three_blocks"]
    printed = capsys.readouterr().out
    assert f"| three_blocks | {row['terminals']} | {row['ms_per_derive']:.2f} |" in printed
    assert row["speedup_vs_paper_way"] == pytest.approx(row["paper_way_ms_per_eval"] / row["ms_per_eval"])


@pytest.mark.parametrize("name", ["three_blocks", "facade", "house", "silo", "mug"])
def test_the_papers_way_scores_the_same_energy(name):
    # the baseline renders with pyrender, one pass per label: an independent renderer and energy
    from workbench.render.contexts import offscreen

    scene = load_scene(DATASETS / name)
    theta = suite.starts(scene.parameters, 1, seed=5)[0]
    with offscreen(scene.camera.width, scene.camera.height) as r:
        paper = bench.paper_way_energy(scene, theta, r)
    assert paper == pytest.approx(objective_for(scene).report(theta).total, rel=2e-3)


def test_bench_suite_fit_view_starts_from_a_wrong_camera_and_reports_the_view_error(tmp_path):
    out = tmp_path / "suite.json"
    rc = main(["bench", "suite", "three_blocks", "--trials", "2", "--methods", "lbfgs", "--workers", "2",
               "--repeat", "1", "--fit-view", "yaw,pitch", "--view-offset", "4", "--json", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["settings"]["fit_view"] == ["yaw", "pitch"] and doc["settings"]["view_offset"] == 4.0
    row = doc["scenes"]["three_blocks"]
    assert row["success_rate"] == 1.0, row
    assert row["median_view_start_axis_deg"] > 1.5 and row["median_view_axis_deg"] < 0.5, row
    assert row["median_view_yfov_deg"] < 1e-9  # not estimated, not moved


def test_bench_paint_paints_inside_the_truth_and_reports_the_json(tmp_path, capsys):
    import json

    from workbench.cli import main
    from workbench.paint_bench import strokes_from_truth
    from workbench.scene import load_scene

    truth = load_scene(DATASETS / "three_blocks" / "scene.toml").truth_labels
    masks = strokes_from_truth(truth, 8, radius=3.0)
    labels = np.unique(truth)
    for k, m in enumerate(masks):  # a disc of radius 3: 29 pixels, each stroke on its cycle's label
        assert m.sum() <= 29 and (truth[m] == labels[k % len(labels)]).mean() > 0.5
    out = tmp_path / "paint.json"
    assert main(["bench", "paint", "three_blocks", "--strokes", "5", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())["paint"]["three_blocks"]
    assert doc["image"] == "640×480" and doc["strokes"] == 5
    assert 0 < doc["median_stroke_ms"] <= doc["max_stroke_ms"]
    assert f"| three_blocks | 640×480 | forest | {doc['first_stroke_ms']:.2f} |" in capsys.readouterr().out
    assert main(["bench", "paint", "nowhere"]) == 1
