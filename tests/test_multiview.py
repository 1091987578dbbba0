"""Multi-view scenes (DESIGN.md "Multi-view scenes"): one θg, several photographs, E = Σ views.

The joint energy and gradient are checked against each view scored on its own as a one-view
scene; the scene format's mistakes against their messages; fit, render and synth on the files
they write; the workbench in a real browser.
"""

import json
import math
import shutil
import threading
from dataclasses import replace

import numpy as np
import pytest
from conftest import DATASETS, free_port, run_cli, wait_for
from PIL import Image

from workbench.fit import objective_for
from workbench.objective import Objective
from workbench.psml import PSMLError
from workbench.scene import load_scene

MUG = DATASETS / "mug_views"


@pytest.fixture(scope="module")
def mug():
    return load_scene(MUG)


def one_view_scene(tmp_path, scene_dir, view: str):
    """View ``view`` of a multi-view scene folder, written out as a one-view scene.toml."""
    import tomllib

    from workbench.synth import camera_toml

    doc = tomllib.loads((scene_dir / "scene.toml").read_text())
    v = next(v for v in doc["views"] if v["name"] == view)
    grammar = (scene_dir / doc["grammar"]).resolve()
    lik = "\n".join(f'{k} = "{(scene_dir / f).resolve()}"' for k, f in v["likelihoods"].items())
    path = tmp_path / view / "scene.toml"
    path.parent.mkdir(parents=True)
    path.write_text(f'grammar = "{grammar}"\nproperties = "{(scene_dir / doc["properties"]).resolve()}"\n'
                    f'blur_sigma = {doc["blur_sigma"]}\nimage = "{(scene_dir / v["image"]).resolve()}"\n'
                    f"{camera_toml(v['camera'])}\n[likelihoods]\n{lik}\n")  # fmt: skip
    return load_scene(path)


def test_a_multi_view_scene_loads_every_view_with_one_label_order(mug):
    assert mug.view_names == ("front", "back", "left")
    assert mug.labels == ("background", "base", "body", "handle")
    for name, v in zip(mug.view_names, mug.views):
        assert v.likelihood.labels == mug.labels
        assert v.truth_labels.shape == (480, 640)
        png = np.asarray(Image.open(MUG / name / "input.png").convert("RGB"))
        np.testing.assert_array_equal(v.image, png)
    # the cameras are the file's: three different eyes around one target
    eyes = np.array([v.camera.eye for v in mug.views])
    assert len({tuple(e.round(3)) for e in eyes}) == 3


def _edited(tmp_path, old: str, new: str, count: int = 1):
    d = tmp_path / "mv"
    shutil.copytree(MUG, d)
    (d / "scene.toml").write_text((d / "scene.toml").read_text().replace('"../../', f'"{DATASETS.parent}/')
                                  .replace(old, new, count))  # fmt: skip
    return d / "scene.toml"


@pytest.mark.parametrize("old, new, message", [
    ('name = "back"', 'name = "FRONT"', "views 1 and 2 are both named 'FRONT'"),
    ('name = "back"', 'name = "../x"', "view 2 needs a name"),
    ('handle = "left/likelihood/handle.png"\n', "", "label(s) handle are rendered by the grammar but have no "
                                                    "likelihood image in view 'left'"),
    ('blur_sigma = 2.0', 'blur_sigma = 2.0\nimage = "front/input.png"', "both [[views]] and a top-level image"),
    ('[truth]\n', '[truth]\nlabels = "front/truth_labels.png"\n', "[truth] labels is per view"),
])  # fmt: skip
def test_a_bad_multi_view_scene_is_refused_with_a_message(tmp_path, old, new, message):
    path = _edited(tmp_path, old, new)
    with pytest.raises(PSMLError) as e:
        load_scene(path)
    assert message in str(e.value) and str(path) in str(e.value)


def test_views_with_different_label_sets_are_refused_and_reordered_lists_are_not(tmp_path):
    extra = 'handle = "left/likelihood/handle.png"\nroof = "left/likelihood/handle.png"\n'
    path = _edited(tmp_path, 'handle = "left/likelihood/handle.png"\n', extra)
    with pytest.raises(PSMLError, match="view 'left' lists the labels background, base, body, handle, roof"):
        load_scene(path)
    # the same labels in another order: the layers follow the first view's order
    swapped = 'handle = "left/likelihood/handle.png"\nbase = "left/likelihood/base.png"\n'
    path = _edited(tmp_path / "b", 'base = "left/likelihood/base.png"\n', "")
    path.write_text(path.read_text().replace('handle = "left/likelihood/handle.png"\n', swapped))
    sc = load_scene(path)
    left = sc.views[2].likelihood
    assert left.labels == sc.labels
    own = np.asarray(Image.open(MUG / "left/likelihood/handle.png").convert("L")) > 127
    assert (left.prob[3] > 0.5)[own].mean() > 0.9  # layer 3 is handle's image, not base's


def test_the_joint_energy_is_the_sum_of_each_view_scored_on_its_own(tmp_path, mug):
    joint = objective_for(mug)
    theta = mug.parameters.values
    alone = [objective_for(one_view_scene(tmp_path, MUG, n)) for n in mug.view_names]
    totals = [o.report(theta).total for o in alone]
    assert joint.report(theta).total == pytest.approx(sum(totals), rel=1e-9)
    npix = sum(o.npix for o in alone)
    assert joint.energy(theta) == pytest.approx(sum(totals) / npix, rel=1e-9)
    assert [r.total for r in joint.reports(theta)] == pytest.approx(totals, rel=1e-9)


@pytest.mark.parametrize("supersample", [1, 2])
def test_the_joint_gradient_is_the_pixel_weighted_sum_of_the_views_gradients(tmp_path, mug, supersample):
    theta = mug.parameters.values + 0.01  # off θ0's round numbers
    joint = objective_for(mug, fit_view=True)
    th = np.concatenate([theta, joint.params.values[joint.n_model :]])
    e, g = joint.energy_and_gradient(th, supersample)
    m, npix, want, e_want = joint.n_model, joint.npix, np.zeros_like(g), 0.0
    for i, v in enumerate(mug.views):  # each view alone, as a one-view problem with its orbit
        o = Objective(mug.grammar, v.camera, v.likelihood, view=joint.parts[i].view)
        ei, gi = o.energy_and_gradient(joint.part_theta(th, i), supersample)
        want[:m] += gi[:m] * o.npix / npix
        want[joint._slices[i]] = gi[m:] * o.npix / npix
        e_want += ei * o.npix / npix
    np.testing.assert_allclose(g, want, rtol=1e-9, atol=1e-12)
    assert e == pytest.approx(e_want, rel=1e-12)
    # and it points where E goes down: a small step against it lowers the energy
    step = -1e-3 * (joint.params.upper - joint.params.lower) * np.sign(g) * joint.params.free
    assert joint.supersampled_energy(th + step, supersample) < e


def test_fit_view_keeps_the_first_views_scale_and_frees_the_others(mug):
    obj = objective_for(mug, fit_view=("yaw", "pitch", "distance"))
    free = dict(zip(obj.params.names, obj.params.free))
    assert not free["view.front.distance"] and free["view.front.yaw"] and free["view.front.pitch"]
    assert free["view.back.distance"] and free["view.left.distance"]
    assert not any(free[f"view.{n}.yfov"] for n in mug.view_names)


def test_the_joint_objective_from_several_threads_matches_one_thread(mug):
    obj = objective_for(mug)
    rng = np.random.default_rng(3)
    ps = mug.parameters
    thetas = [ps.from_unit(u) for u in rng.uniform(0.2, 0.8, (12, len(ps.names)))]
    serial = [objective_for(mug, obj.renderer).energy(t) for t in thetas]
    got = [None] * len(thetas)

    def work(k):
        for j in range(k, len(thetas), 4):
            got[j] = obj.energy(thetas[j])

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == pytest.approx(serial, rel=1e-12)


def test_worker_processes_evaluate_the_joint_energy(mug):
    from workbench.parallel import EvaluatorPool

    obj = objective_for(mug)
    thetas = [mug.parameters.values * f for f in (1.0, 0.97, 1.03)]
    with EvaluatorPool(obj, 2) as pool:
        got = [e for e, _ in pool.energies(1.0, thetas)]
    assert got == pytest.approx([obj.energy(t) for t in thetas], rel=1e-9)


def test_fit_recovers_the_mug_from_three_views_and_writes_each_view(tmp_path):
    out = tmp_path / "fit"
    code, _, err = run_cli("fit", str(MUG), "--method", "lbfgs", "--out", str(out), "--quiet", timeout=300)
    assert code == 0, err
    doc = json.loads((out / "result.json").read_text())
    assert set(doc["views"]) == {"front", "back", "left"}
    assert sum(v["energy"] for v in doc["views"].values()) == pytest.approx(doc["energy"], rel=1e-9)
    for name, v in doc["views"].items():
        labels = np.asarray(Image.open(out / name / "labels.png").convert("RGB"))
        assert labels.shape == (480, 640, 3)
        truth = np.asarray(Image.open(MUG / name / "truth_labels.png"))
        mask = np.asarray(Image.open(out / name / "masks" / "handle.png")) > 0
        handle = load_scene(MUG).labels.index("handle")
        # the handle mask written for this view is this view's: it overlaps its own truth
        if (truth == handle).any():
            assert (mask & (truth == handle)).sum() > 0.9 * (truth == handle).sum()
        assert v["pixel_accuracy"] > 0.99
    assert doc["truth"]["max_error_pct"] < 2.0


def test_fit_view_on_three_views_recovers_a_turned_camera(mug):
    """The back camera is turned 2° about the mug; the others are right. With θg held at its
    truth, L-BFGS-B on the joint exact gradient brings the back view back and leaves the others
    where they are. (The whole search, θg and three views from random starts, is the benchmark's:
    README "Several photographs".)"""
    from workbench.fit import fit
    from workbench.view import view_error

    ref = objective_for(mug, fit_view=True).view[1]
    wrong = ref.camera(ref.parameters.values + np.array([2.0, -1.0, 0, 0]))
    scene = mug.with_view(1, replace(mug.view(1), camera=wrong))
    obj = objective_for(scene, fit_view=True, fixed=scene.parameters.names)
    truth = scene.parameters.with_values(scene.truth_params).values
    res = fit(scene, "lbfgs", theta0=truth, objective=obj)
    before = view_error(wrong, mug.views[1].camera)["axis_deg"]
    after = [view_error(c, v.camera)["axis_deg"] for c, v in zip(obj.cameras_at(res.theta), mug.views)]
    assert before > 2.0 and max(after) < 0.1, (before, after)


def test_synth_with_two_cameras_makes_a_two_view_scene(tmp_path):
    for name, eye in (("east", "[20.0, 6.0, 10.0]"), ("west", "[-10.0, 6.0, 10.0]")):
        (tmp_path / f"{name}.toml").write_text(f"[camera]\nwidth = 160\nheight = 120\nyfov_deg = 50.0\n"
                                               f"eye = {eye}\ntarget = [5.0, 3.0, 4.0]\n")  # fmt: skip
    out = tmp_path / "scene"
    code, _, err = run_cli("synth", str(DATASETS.parent / "grammars/building_mass.psml"), "--truth",
                           str(DATASETS / "three_blocks/truth.properties"), "--camera", str(tmp_path / "east.toml"),
                           "--camera", str(tmp_path / "west.toml"), "--blur", "1", "--out", str(out))  # fmt: skip
    assert code == 0, err
    sc = load_scene(out)
    assert sc.view_names == ("east", "west")
    assert (out / "west" / "likelihood" / "north.png").is_file()
    # the truth labels are each camera's own render: the east view sees the east label, and the
    # two differ
    east, west = (v.truth_labels for v in sc.views)
    assert (east == sc.labels.index("east")).any() and not np.array_equal(east, west)
    code, _, err = run_cli("synth", str(DATASETS.parent / "grammars/building_mass.psml"), "--truth",
                           str(DATASETS / "three_blocks/truth.properties"), "--camera", str(tmp_path / "east.toml"),
                           "--camera", str(tmp_path / "east.toml"), "--out", str(tmp_path / "bad"))  # fmt: skip
    assert code == 1 and "views need different, non-empty names" in err, err


def test_render_writes_a_folder_per_view_and_the_energy_of_each(tmp_path, mug):
    out = tmp_path / "r"
    code, _, err = run_cli("render", str(MUG), "--out", str(out))
    assert code == 0, err
    doc = json.loads((out / "energy.json").read_text())
    assert sum(v["energy"] for v in doc["views"].values()) == pytest.approx(doc["energy"], rel=1e-9)
    obj = objective_for(mug)
    theta = mug.parameters.values
    for i, name in enumerate(mug.view_names):
        lm = np.asarray(Image.open(out / name / "masks" / "body.png")) > 0
        want = obj.parts[i].label_map(theta) == mug.labels.index("body")
        np.testing.assert_array_equal(lm, want)


@pytest.mark.browser
def test_the_workbench_draws_every_view_and_switches_the_photo(browser, tmp_path):
    from test_browser import ENERGY

    from workbench.viewer import serve

    wb = serve(MUG, port=free_port(), block=False, root=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"http://127.0.0.1:{wb.server.get_port()}")
        page.get_by_text(ENERGY).first.wait_for(timeout=60_000)
        wait_for(lambda: wb.server.get_clients() and wb.label_map is not None)
        want = {"/camera", "/views/front", "/views/back", "/views/left"}  # drawn just after the render
        wait_for(lambda: want <= set(wb.server.scene._handle_from_node_name))
        page.get_by_text("per view: front").wait_for(timeout=20_000)
        front_map = wb.label_map.copy()
        page.get_by_label("photograph", exact=True).click()
        page.get_by_role("option", name="back", exact=True).click()
        wait_for(lambda: wb.state.active == 1 and not np.array_equal(wb.label_map, front_map), timeout=20)
        # what the page shows now is the back view's render of the same θ
        np.testing.assert_array_equal(wb.label_map, objective_for(wb.scene).parts[1].label_map(wb.theta))
        wait_for(lambda: not wb.frusta._nodes["back"].visible and wb.frusta._nodes["front"].visible)
        page.close()
    finally:
        wb.close()


def test_sweeps_are_a_setting_of_the_cma_searchers_only(tmp_path):
    code, _, err = run_cli("fit", str(DATASETS / "facade_pair"), "--method", "gd", "--sweeps", "1",
                           "--out", str(tmp_path / "x"))  # fmt: skip
    assert code == 1 and "--sweeps applies to --method robust or cmaes only" in err, err


def test_stepping_with_the_view_moves_every_views_camera_and_reset_restores_them(tmp_path):
    """The workbench's Estimate the view on a multi-view scene: each Step moves all three
    cameras (one θv each), a history entry keeps the three, Export writes NAME/camera.toml for
    each, and Reset puts the scene's own cameras back."""
    import tomllib

    from workbench.camera import camera_from_dict
    from workbench.viewer import serve
    from workbench.viewer.fitting import FitRequest

    wb = serve(MUG, port=free_port(), block=False, root=tmp_path)
    try:
        cams0 = [v.camera for v in wb.scene.views]
        req = FitRequest("gd", {"gamma": 0.02, "eps": 1e-7, "gradient": "exact", "max_iter": 10}, fit_view=True)
        for _ in range(2):
            wb.fitter.step(req)
        moved = [v.camera for v in wb.scene.views]
        assert all(not np.allclose(m.pose, c.pose) for m, c in zip(moved[1:], cams0[1:]))
        assert len(wb.history[-1].cameras) == 3
        for m, h in zip(moved, wb.history[-1].cameras):
            np.testing.assert_allclose(h.pose, m.pose)
        out = wb.export("view")
        for name, m in zip(wb.scene.view_names, moved):
            if (out / name / "camera.toml").exists():
                back = camera_from_dict(tomllib.loads((out / name / "camera.toml").read_text())["camera"])
                np.testing.assert_allclose(back.pose, m.pose, atol=1e-9)
        assert (out / "back" / "camera.toml").exists()
        wb.reset()
        assert all(v.camera is c for v, c in zip(wb.scene.views, cams0))
    finally:
        wb.close()


def test_each_view_proposes_a_start_and_the_joint_energy_picks_it():
    """facade_pair's left view alone leads most random starts into a basin of too few floors;
    its right view does not. The joint search starts from the view proposal the joint energy
    prefers: there the floor and bay counts are the truth's."""
    from workbench.fit import _proposed_start
    from workbench.suite import starts

    sc = load_scene(DATASETS / "facade_pair")
    obj = objective_for(sc)
    theta0 = starts(sc.parameters, 2, 0)[1]  # a start from which robust without proposals failed
    got = _proposed_start(obj, "robust", theta0, {})
    assert obj.energy(got) < obj.energy(theta0)
    v, t = sc.parameters.as_dict(got), sc.truth_params

    def counts(p):  # as facade.psml computes them
        tile = p["window.width"] + p["window.wallpane"]
        floors = math.floor(p["facade.height"] / p["floor.height"])
        return floors, math.floor((p["facade.width"] - p["window.wallpane"]) / tile)

    assert counts(v) == counts(t), (counts(v), counts(t))


def test_a_run_goes_on_when_another_photograph_is_shown(tmp_path):
    """Switching the shown view changes what the page shows, not the problem: a Run keeps
    publishing and ends with its result (an Apply or an upload would stop it)."""
    from workbench.viewer import serve
    from workbench.viewer.fitting import FitRequest

    wb = serve(MUG, port=free_port(), block=False, root=tmp_path)
    try:
        req = FitRequest("gd", {"gamma": 0.02, "eps": 0.0, "gradient": "exact", "max_iter": 60})
        wb.fitter.run(req)
        wait_for(lambda: len(wb.history) >= 3, timeout=60)
        assert wb.fit_thread.is_alive()
        n = len(wb.history)
        wb.show_view("back")
        wb.fitter.join()
        assert wb.last_fit is not None and "the scene changed" not in wb.panels._status.content
        assert len(wb.history) > n and wb.state.active == 1
    finally:
        wb.close()
