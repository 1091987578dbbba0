"""The pieces behind the workbench's daily tools, against hand-worked cases: photo-plane picking,
scribbles (from several threads), the stroke classifier, fix toggles, uploads of θ, Export."""

import html
import json
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import DATASETS, free_port, wait_for

from workbench.camera import Camera


def cam():
    return Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), yfov_deg=60.0, width=64, height=48)


def test_a_ray_through_a_pixel_centre_meets_the_photo_plane_at_that_pixel():
    from workbench.viewer.paint import pixel_of_ray

    c = cam()
    for u, v in ((0.5, 0.5), (31.5, 20.5), (63.5, 47.5)):
        d = np.array([(u - c.cx) / c.fx, -(v - c.cy) / c.fy, -1.0])  # OpenGL camera = world here
        np.testing.assert_allclose(pixel_of_ray(c, 5.0, (0, 0, 0), d), (u, v), atol=1e-9)
    # from anywhere else: a ray aimed at the plane's top-left corner lands on pixel (0, 0)
    tl = c.frustum_corners(5.0)[0]
    o = np.array([3.0, -2.0, 4.0])
    np.testing.assert_allclose(pixel_of_ray(c, 5.0, o, tl - o), (0.0, 0.0), atol=1e-9)
    assert pixel_of_ray(c, 5.0, o, o - tl) is None  # pointing away
    assert pixel_of_ray(c, 5.0, (0, 0, 0), (1.0, 0.0, 0.0)) is None  # parallel to the plane


def test_the_photo_hangs_behind_the_far_side_of_the_model():
    from workbench.model import Model, Terminal
    from workbench.viewer.drawing import photo_depth

    lo, hi = np.zeros(3), np.ones(3)
    box = Terminal("a", "s", "box", np.array([-0.5, -0.5, -6.0]), np.eye(3), np.array([1.0, 1.0, 2.0]), lo, hi, lo, hi)
    assert photo_depth(cam(), Model([box])) == pytest.approx(6.0 * 1.05)


def test_discs_boxes_undo_and_clear_paint_the_pixels_a_loop_says():
    from workbench.viewer.paint import ERASE, Scribbles

    s = Scribbles(10, 12)
    assert s.disc((4.0, 5.0), 2.0, 1)
    want = np.full((10, 12), -1)
    for y in range(10):
        for x in range(12):
            if (x + 0.5 - 4) ** 2 + (y + 0.5 - 5) ** 2 <= 4:
                want[y, x] = 1
    np.testing.assert_array_equal(s.targets(), want)
    assert s.box((8.2, 1.0), (10.7, 3.0), 2)  # corners in any order, partly covered pixels included
    want[1:3, 8:11] = 2
    np.testing.assert_array_equal(s.targets(), want)
    assert not s.box((20, 20), (30, 30), 2)  # outside the photo: nothing, and no undo entry
    assert s.disc((4.0, 5.0), 1.0, ERASE)
    assert s.undo() and s.undo()
    np.testing.assert_array_equal(s.targets()[want == 1], 1)
    assert (s.targets()[want == 2] == -1).all()
    assert s.clear() and s.painted() == 0


def test_strokes_from_many_threads_all_land():
    from workbench.viewer.paint import Scribbles

    s = Scribbles(40, 80)
    go = threading.Barrier(8)

    def paint(k):
        go.wait()
        for r in range(5):
            s.box((k * 10, r * 8), (k * 10 + 10, r * 8 + 8), k)

    threads = [threading.Thread(target=paint, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    np.testing.assert_array_equal(s.targets(), np.repeat(np.arange(8), 10)[None].repeat(40, 0))


def test_the_stroke_classifier_agrees_with_the_full_one():
    from conftest import scribbles_from

    from workbench.classify import classify_scribbles, classify_strokes, scribble_targets
    from workbench.scene import load_scene

    s = load_scene(DATASETS / "three_blocks" / "scene.toml")
    scr = scribbles_from(s.truth_labels, s.labels)
    full, _ = classify_scribbles(s.image, scr, s.labels)
    quick, _ = classify_strokes(s.image, scribble_targets(scr, s.labels), s.labels)
    assert quick.shape == full.shape and np.allclose(quick.sum(0), 1.0, atol=1e-5)
    assert (quick.argmax(0) == full.argmax(0)).mean() > 0.95
    assert (quick.argmax(0) == s.truth_labels).mean() > 0.9


def test_uncertainty_is_zero_when_sure_and_one_when_uniform():
    from workbench.viewer.drawing import uncertainty

    p = np.zeros((4, 1, 2))
    p[:, 0, 0] = 0.25
    p[2, 0, 1] = 1.0
    np.testing.assert_allclose(uncertainty(p)[0], [1.0, 0.0], atol=1e-9)


def test_a_key_press_moves_a_slider_a_hundredth_unless_the_properties_say():
    from workbench.psml.properties import Parameter
    from workbench.viewer.panels import _slider_step

    assert _slider_step(Parameter("a", 8.5, 6.0, 14.0, 8.0 / 1000)) == pytest.approx(0.1)
    assert _slider_step(Parameter("a", 3.0, 1.5, 4.0, 2.5 / 1000)) == pytest.approx(0.05)
    assert _slider_step(Parameter("a", 3.0, 1.5, 4.0, 0.3)) == 0.3  # a `.step` given


def test_fixed_parameters_stay_in_gd_and_lbfgs():
    from workbench.fit import fit, objective_for
    from workbench.scene import load_scene

    s = load_scene(DATASETS / "three_blocks" / "scene.toml")
    name = s.parameters.names[2]
    for method in ("gd", "lbfgs"):
        obj = objective_for(s, fixed={name})
        res = fit(s, method, objective=obj, max_iter=4)
        assert res.theta[2] == s.parameters.values[2]
        assert np.abs(res.theta - s.parameters.values).max() > 1e-3
    with pytest.raises(KeyError, match=r"unknown parameter.*nope"):
        objective_for(s, fixed={"nope"})


def test_theta_from_an_uploaded_properties_file():
    from workbench.psml import PSMLError
    from workbench.scene import load_scene
    from workbench.viewer.files import theta_from_properties
    from workbench.viewer.inputs import InputError

    ps = load_scene(DATASETS / "three_blocks" / "scene.toml").parameters
    a, b = ps.params[0], ps.params[1]
    theta = theta_from_properties("t.properties", f"{a.name} = {a.min}\n{a.name}.max = 99\n".encode(), ps)
    want = ps.values.copy()
    want[0] = a.min
    np.testing.assert_array_equal(theta, want)  # metadata ignored, the rest keep θ0
    with pytest.raises(InputError, match=r"`t.properties`:1:6 sets zz, which this grammar does not have \(its "):
        theta_from_properties("t.properties", b"zz = 1\n", ps)
    typo = f"{a.name} = {a.min}\n{a.name[:-2] + a.name[-1] + a.name[-2]} = 1\nzz = 2\n".encode()  # two letters swapped
    with pytest.raises(InputError, match=rf"`t.properties`:2:\d+ sets \S+ \(and 1 more\), which this grammar does "
                                         rf"not have: did you mean {a.name}\?"):  # fmt: skip
        theta_from_properties("t.properties", typo, ps)
    with pytest.raises(PSMLError) as e:
        theta_from_properties("t.properties", f"# x\n{b.name} = {b.max + 1}\n".encode(), ps)
    assert str(e.value).startswith("t.properties:2:") and "outside its bounds" in str(e.value)
    with pytest.raises(InputError, match="not UTF-8 text"):
        theta_from_properties("t.properties", b"\xff\xfe", ps)


def test_the_fit_tab_starts_on_the_method_workbench_fit_uses(tmp_path):
    # the page's Run fits as `workbench fit SCENE` does with no --method (until 2026-12-21 it
    # started on gd, which from θ0 climbs on the facade and fits no house or facade of the suite)
    from workbench.cli import build_parser
    from workbench.viewer import Workbench

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    cli_default = sub.choices["fit"].get_default("method")
    wb = Workbench(DATASETS / "three_blocks", port=free_port(), root=tmp_path)
    try:
        assert wb.panels._method.value == cli_default == "robust"
        assert wb.fit_request().method == "robust" and wb.fit_request().settings == {"seed": 0}
    finally:
        wb.close()


@pytest.fixture(scope="module")
def wb(tmp_path_factory):
    from workbench.viewer import Workbench

    wb = Workbench(DATASETS / "three_blocks", port=free_port(), root=tmp_path_factory.mktemp("root"))
    wb.panels._method.value = "gd"  # these tests step the paper's descent (the page's default is robust)
    yield wb
    wb.close()


def test_export_after_steps_says_how_theta_was_made(wb):
    wb.reset()
    for _ in range(2):
        wb.step()
    out = wb.export("steps")
    doc = json.loads((out / "result.json").read_text())
    assert doc["method"] == "steps" and doc["iterations"] == 2 and doc["seconds"] > 0
    assert (out / "params.properties").read_text().startswith("# fitted by the browser workbench (Step clicks)")
    np.testing.assert_allclose(list(doc["params"].values()), wb.theta)


def test_strokes_painted_from_many_threads_retrain_once_they_settle(wb):
    from workbench.viewer.brush import Stroke

    wb.open_scene("three_blocks")
    old = wb.scene.likelihood
    truth = wb.scene.truth_labels
    go = threading.Barrier(4)
    spots = []
    for k in range(4):
        ys, xs = np.nonzero(truth == k)
        spots.append((k, (xs[len(xs) // 2] + 0.5, ys[len(ys) // 2] + 0.5)))

    def paint(k, xy):
        go.wait()
        wb.brush.paint(Stroke(k, xy, radius=4.0))

    threads = [threading.Thread(target=paint, args=s) for s in spots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wait_for(lambda: wb.brush.idle.is_set() and wb.scene.likelihood is not old, timeout=60)
    assert wb.brush.idle.wait(60)
    t = wb.brush.targets()
    for k, (x, y) in spots:
        assert t[int(y), int(x)] == k
    assert "Likelihoods from a **forest** on" in wb.panels._paint_msg.content
    assert (wb.scene.likelihood.prob.argmax(0)[t >= 0] == t[t >= 0]).mean() > 0.9


def test_a_scene_folder_under_the_root_opens_and_joins_the_list(wb):
    from conftest import scene_copy

    from workbench.viewer.inputs import InputError

    dst = scene_copy(wb.root / "mine", "facade")  # root/mine/s/scene.toml
    name = wb.open_folder("mine/s")
    assert name == "mine/s" and wb.scene.path == dst / "scene.toml" and wb.scenes[name] == dst / "scene.toml"
    assert wb.panels._scene.value == "mine/s" and "mine/s" in wb.panels._scene.options
    with pytest.raises(InputError, match="outside"):
        wb.open_folder(str(DATASETS / "house"))
    with pytest.raises(InputError, match=r"holds no scene\.toml"):
        wb.open_folder("mine")
    wb.open_scene("three_blocks")


def test_the_grammar_editor_saves_inside_the_root_and_marks_a_failed_apply_stale(wb):
    from workbench.viewer.inputs import InputError

    wb.open_scene("three_blocks")
    text = "grammar Draft {\n  half a thought\n"  # does not parse: saved all the same
    path = wb.files.save_grammar("drafts/draft.psml", text)
    assert path == wb.root / "drafts" / "draft.psml" and path.read_text() == text
    for bad, msg in (("../x.psml", "outside"), ("drafts/draft.txt", "ends in .psml"), ("drafts", "ends in .psml")):
        with pytest.raises(InputError, match=msg):
            wb.files.save_grammar(bad, text)
    wb.panels._source.value = text
    wb.apply_grammar(text)
    assert wb.apply_idle.wait(30)
    assert "**Error**" in wb.panels._grammar_msg.content
    # named by the scene's grammar file, but of the editor's text: said so
    name = Path(wb.scene.grammar.file).name
    assert f"{name}:2:" in wb.panels._grammar_msg.content
    assert f"(in the editor's text: {name} on disk is unchanged until Save grammar)" in wb.panels._grammar_msg.content
    assert wb.panels._tree.content.startswith("**Derivation — stale**")
    assert "background:rgba(230,60,60" in wb.panels._listing.content  # the error's line, highlighted
    # a long line is quoted around its caret, narrow enough not to wrap in the panel (the caret was
    # then under another word); the listing shows the whole of the error's line
    from workbench.viewer.page import PANEL_QUOTE

    line = "        double x = 1 + 2 + 3 + 4 + 5 + 6 + 7 + 8 + 9 + 10 + 11 + 12 + 13 + 14 ) + 15;"
    long = f"grammar Draft {{\n    method Draft() {{\n{line}\n    }}\n}}\n"
    wb.panels._source.value = long
    wb.apply_grammar(long)
    assert wb.apply_idle.wait(30)
    lines = wb.panels._grammar_msg.content.splitlines()
    assert f"{name}:3:{line.index(')') + 1}: unexpected ')'" in lines[2], lines
    quote, caret = lines[3], lines[4]
    assert quote == "    …+ 9 + 10 + 11 + 12 + 13 + 14 ) + 15;" and len(quote) <= 4 + PANEL_QUOTE + 2, lines
    assert caret == " " * quote.index(")") + "^", lines
    marked = wb.panels._listing.content.split("rgba(230,60,60")[1].split("</span></span>")[0]
    assert "white-space:pre-wrap" in marked and html.escape(line.strip()) in marked
    wb.panels._revert()
    assert wb.panels._source.value == wb.source == wb.scene.grammar.source


def test_view_estimation_from_the_fit_tab_moves_the_scene_camera(wb):
    from workbench.viewer.fitting import FitRequest

    wb.open_scene("three_blocks")
    before = wb.scene.camera
    wb.fitter.run(FitRequest("lbfgs", {"max_iter": 3}, fit_view=True))
    wait_for(lambda: wb.last_fit is not None and not wb.fit_thread.is_alive(), timeout=120)
    assert len(wb.last_fit.history[-1].theta) == len(wb.objective.params)  # θg: the view went into the camera
    assert not np.allclose(wb.scene.camera.pose, before.pose)
    np.testing.assert_allclose(wb.scene.camera.pose, wb.objective.camera.pose)
    assert "lbfgs:" in wb.panels._status.content
    wb.open_scene("three_blocks")


def test_a_fit_says_why_it_ended():
    from workbench.fit import FitResult
    from workbench.optimize import Iteration
    from workbench.viewer.fitting import FitRequest, ended

    def res(n, stopped=False):
        its = [Iteration(i, np.zeros(1), 1.0, 0, 0) for i in range(n + 1)]
        return FitResult("gd", np.zeros(1), np.zeros(1), 1.0, 2.0, its, stopped=stopped)

    gd = FitRequest("gd", {"max_iter": 5})
    assert ended(gd, res(5)) == "iteration limit reached (5)"
    assert ended(gd, res(3)) == "converged after 3 iterations"
    assert ended(gd, res(2, stopped=True)) == "stopped at iteration 2"
    assert ended(FitRequest("robust", {"seed": 0}), res(40)) == "finished (40 iterations)"


def test_a_step_that_raised_the_energy_says_so_in_the_status(wb):
    """A new user's find: gd Steps on the facade went 148,150 → 156,231 → 251,773 and the status
    said only "step 3 (gd)"."""
    from workbench.viewer.fitting import FitRequest, rose_note

    assert rose_note(148_150.0, 156_231.0, "gd") == ": E rose by 8,081.0 (a smaller γ, or Run robust)"
    assert rose_note(5.0, 7.5, "cmaes") == ": E rose by 2.5"
    assert rose_note(156_231.0, 148_150.0, "gd") == rose_note(3.0, 3.0, "gd") == ""
    wb.open_scene("three_blocks")  # γ = 0.5: plain gd climbs here at once (E 0.78 → 1.65 per pixel), then falls
    req = FitRequest("gd", {"gamma": 0.5, "eps": 1e-7, "gradient": "exact", "max_iter": 8})
    wb.fitter.step(req)
    (a, b), status = [e.energy for e in wb.history], wb.panels._status.content  # the start and the Step
    assert b > a and status == f"step 1 (gd): E rose by {b - a:,.1f} (a smaller γ, or Run robust)", status
    wb.fitter.step(req)
    assert wb.history[2].energy < b and wb.panels._status.content == "step 2 (gd)"
    # from where the Step starts, not from the history's last entry: after a jump back to entry 1
    wb.fitter.jump(1)
    wb.fitter.step(req)
    c = wb.history[3].energy
    assert wb.panels._status.content == "step 3 (gd)" + (f": E rose by {c - b:,.1f} (a smaller γ, or Run robust)"
                                                         if c > b else "")  # fmt: skip
    wb.fitter.reset()


def test_a_fit_that_ended_above_its_lowest_energy_says_where_that_was():
    from workbench.fit import FitResult
    from workbench.optimize import Iteration
    from workbench.viewer.fitting import lowest_note

    def res(energies):
        its = [Iteration(i, np.zeros(1), e, 0, 0) for i, e in enumerate(energies)]
        return FitResult("gd", np.zeros(1), np.zeros(1), energies[-1], energies[0], its)

    assert lowest_note(res([3.0, 1.0, 2.0, 2.5]), 100) == ("; E was lowest at iteration 1 (100.0, against 250.0 at "
                                                             "the end): the history slider goes back there")  # fmt: skip
    assert lowest_note(res([3.0, 1.0, 2.0, 2.5]), 100, {0: 4, 1: 5, 2: 6, 3: 7}).endswith(": history entry 5 goes "
                                                                                       "back there")  # fmt: skip
    assert lowest_note(res([3.0, 2.0, 1.0]), 100) == "" and lowest_note(res([3.0]), 100) == ""


def test_a_run_after_a_step_names_the_history_entry_of_its_lowest_energy(wb):
    """A new user's find: after a Step, a Run's "lowest at iteration 11" was the history
    slider's entry 13 (the start and the Step come first). The note now names the entry; Stop is
    greyed out unless a Run goes."""
    import re

    from workbench.viewer.fitting import FitRequest

    wb.open_scene("three_blocks")
    assert wb.panels.buttons["Stop"].disabled
    req = FitRequest("gd", {"gamma": 0.5, "eps": 1e-7, "gradient": "exact", "max_iter": 8})
    wb.fitter.step(req)
    assert len(wb.history) == 2  # the start and the Step
    wb.fitter.run(req)
    wb.fitter.join()
    assert wb.panels.buttons["Stop"].disabled  # (enabled while a Run goes: the test below)
    msg = wb.panels._status.content
    m = re.search(r"E was lowest at iteration (\d+) \(([\d,.]+), against [\d,.]+ at the end\): history entry (\d+)", msg)
    assert m, msg  # with γ = 0.5 plain gd climbs here (its E: 0.78, 1.65, 0.22, 1.21, … from θ0)
    i, low, at = int(m[1]), float(m[2].replace(",", "")), int(m[3])
    assert at == i + 2  # the Run's iteration 0 is entry 2, after the start and the Step
    energies = [e.energy for e in wb.history]
    assert abs(energies[at] - low) <= 0.05 + 1e-9 * low and energies[at] == min(energies[2:])
    wb.fitter.reset()


def test_a_robust_run_ends_on_the_theta_it_returns(wb, monkeypatch):
    """robust returns its best θ, but its last iteration may be a probe it turned down (the fine
    CMA-ES's end): the θ on screen after the Run was not the history's last entry, where the
    slider sat, the status called it "lowest at iteration k … against E at the end", and the
    files (energy.csv, energy.png, result.json's history) ended on the probe. Its answer now
    comes last, once more; the first entry of a Run from an empty history is the start."""
    from workbench.viewer.fitting import RUN_DRAW_INTERVAL, FitRequest

    wb.open_scene("three_blocks")
    wb.fitter.reset()
    shown, publish = [], wb.fitter._publish
    monkeypatch.setattr(wb.fitter, "_publish", lambda *a: (shown.append(time.perf_counter()), publish(*a)))
    wb.fitter.run(FitRequest("robust", {"seed": 0}))
    wb.fitter.join()
    assert not wb.fit_thread.is_alive()
    res, last = wb.last_fit, wb.history[-1]
    # every iteration is in the history, but the page is sent one at most every RUN_DRAW_INTERVAL
    # (and the answer at the end): a page drawing each of them stopped answering clicks
    gaps = np.diff(shown[:-1])
    assert len(res.history) > 20 and len(shown) < len(res.history) / 2 and (gaps >= 0.9 * RUN_DRAW_INTERVAL).all(), gaps
    energies = [h.energy for h in res.history]
    assert energies[-2] > energies[-1] == min(energies)  # this Run did end on a probe it turned down
    assert any(np.array_equal(h.theta, res.theta) for h in res.history[:-1])  # the answer, repeated
    np.testing.assert_array_equal(res.history[-1].theta, res.theta)
    np.testing.assert_array_equal(last.theta, res.theta)
    np.testing.assert_array_equal(wb.theta, res.theta)
    assert last.energy == min(e.energy for e in wb.history) and "lowest" not in wb.panels._status.content
    assert last.energy == pytest.approx(res.energy, rel=1e-9)  # the result's own report of its θ
    assert wb.panels._history.value == len(wb.history) - 1
    assert wb.history[0].what == "start" and wb.history[1].what == "robust"
    # the search's iterations are counted, not the answer's repeat, which keeps its own number
    n, k = res.history[-2].index, [h.index for h in res.history[:-1] if np.array_equal(h.theta, res.theta)][-1]
    assert res.history[-1].index == k < n and f"finished ({n} iterations)" in wb.panels._status.content
    assert len(wb.history) == len(res.history)
    # the files say the same: energy.csv and result.json's history end on the returned θ's energy
    out = wb.export("robust")
    rows = (out / "energy.csv").read_text().split()
    assert rows[-1].split(",")[0] == str(k) and float(rows[-1].split(",")[1]) == pytest.approx(res.energy, rel=1e-6)
    doc = json.loads((out / "result.json").read_text())
    assert doc["history"][-1]["energy"] == pytest.approx(doc["energy"], rel=1e-6)
    wb.fitter.reset()
    assert wb.panels._progress.value == 0.0  # not left full from the Run


def test_a_change_of_scene_state_stops_a_run_and_a_step_waits_for_no_run(wb):
    from workbench.viewer.fitting import FitRequest
    from workbench.viewer.inputs import InputError

    wb.open_scene("three_blocks")
    wb.fitter.run(FitRequest("robust", {"seed": 0}))
    wait_for(lambda: len(wb.history) >= 2, timeout=60)
    assert wb.panels.buttons["Step"].disabled  # greyed out on the page while the Run goes
    assert not wb.panels.buttons["Stop"].disabled  # and Stop, greyed out before, is not
    with pytest.raises(InputError, match="a Run is going"):  # and refused if a page clicks it anyway
        wb.step()
    layer = np.full(wb.scene.likelihood.shape, 0.3, np.float32)
    assert wb.set_likelihood_layer("east", layer, wb.state.serial)  # an upload while it runs
    n = len(wb.history)
    wb.fitter.join()
    assert not wb.panels.buttons["Step"].disabled
    assert not wb.fit_thread.is_alive() and wb.last_fit is None
    assert len(wb.history) <= n + 1  # at most the iteration in flight when the upload landed
    assert wb.panels._progress.value == 0.0  # robust has no known end: a bar left full read as done
    # the sliders show the last entry's θ, where the scrubber sits (the page is sent at most two a second)
    np.testing.assert_array_equal(wb.theta, wb.history[-1].theta)
    assert wb.panels._history.value == len(wb.history) - 1
    assert "the scene changed" in wb.panels._status.content
    assert not wb.set_image(wb.scene.image.copy(), wb.state.serial - 1)  # an upload for an older scene
    wb.open_scene("three_blocks")


def test_a_stepped_view_and_reset_move_the_camera_and_back(wb, tmp_path):
    from workbench.camera import camera_from_dict
    from workbench.viewer.fitting import FitRequest

    wb.open_scene("three_blocks")
    cam0 = wb.scene.camera
    req = FitRequest("gd", {"gamma": 0.02, "eps": 1e-7, "gradient": "exact", "max_iter": 10}, fit_view=True)
    for _ in range(2):
        wb.fitter.step(req)
    moved = wb.scene.camera
    assert moved is not cam0 and not np.allclose(moved.pose, cam0.pose)
    assert wb.history[-1].camera is moved or np.allclose(wb.history[-1].camera.pose, moved.pose)
    wb.fitter.jump(0)  # the start entry: scored with the scene's own camera
    wait_for(lambda: np.allclose(wb.scene.camera.pose, cam0.pose))
    wb.fitter.jump(2)
    out = wb.export("view")
    import tomllib

    back = camera_from_dict(tomllib.loads((out / "camera.toml").read_text())["camera"])
    np.testing.assert_allclose(back.pose, wb.scene.camera.pose, atol=1e-9)
    assert "camera.toml" in json.loads((out / ".workbench-set.json").read_text())["files"]  # in the set
    wb.reset()
    assert wb.scene.camera is cam0
    # exported again at the scene's own camera: no camera.toml left from the fitted view
    assert wb.export("view") == out and not (out / "camera.toml").exists()
    wb.open_scene("three_blocks")


def test_a_symlink_loop_under_the_root_is_refused_not_a_traceback(wb):
    from workbench.viewer.app import scenes_available
    from workbench.viewer.inputs import InputError

    (wb.root / "loop").mkdir()
    (wb.root / "loop" / "scene.toml").symlink_to(wb.root / "loop" / "scene.toml")
    assert "loop" not in scenes_available(wb.root)
    with pytest.raises(InputError, match="cannot be resolved"):
        wb.open_folder("loop/scene.toml")


def test_a_stored_classifier_under_the_root_gives_the_shown_photo_its_likelihoods(wb):
    from conftest import scribbles_from

    from workbench.classify import classify_scribbles
    from workbench.parse import save_classifier
    from workbench.viewer.inputs import InputError

    wb.open_scene("three_blocks")
    scene = wb.state.scene
    _, clf = classify_scribbles(scene.image, scribbles_from(scene.truth_labels, scene.labels), scene.labels, "gmm")
    save_classifier(clf, wb.root / "models" / "blocks.joblib")
    _, other = classify_scribbles(scene.image, scribbles_from(scene.truth_labels, scene.labels),
                                  ("background", "a", "b", "c"), "gmm")  # fmt: skip
    save_classifier(other, wb.root / "other.joblib")
    (wb.root / "junk.joblib").write_bytes(b"not a pickle")
    assert set(wb.stored_classifiers()) == {"models/blocks.joblib", "other.joblib", "junk.joblib"}
    wb.panels._stored.value = "models/blocks.joblib"
    before = wb.state.shown.likelihood.prob.copy()
    wb.panels._apply_stored()  # the button's handler: the page's choice checked against the listing
    after = wb.state.shown.likelihood.prob
    assert "models/blocks.joblib" in wb.panels._paint_msg.content
    assert not np.allclose(before, after)
    agree = (after.argmax(0) == scene.truth_labels).mean()
    assert agree > 0.9, agree  # a classifier of this photo's own strokes
    with pytest.raises(InputError, match="the classifier knows background, a, b, c"):
        wb.apply_classifier("other.joblib")
    with pytest.raises(InputError, match="not a classifier file"):
        wb.apply_classifier("junk.joblib")
    with pytest.raises(InputError, match="no stored classifier"):
        wb.apply_classifier("../outside.joblib")
    wb.panels._stored.value = "../outside.joblib"
    with pytest.raises(InputError, match="not one of the offered choices"):
        wb.panels._apply_stored()
    wb.open_scene("three_blocks")


def test_a_stored_learned_guided_stage_draws_the_guided_view_while_its_likelihoods_hold(wb):
    # a small auto-context chain and a guided stage trained on the facade scene's photo and its
    # mirror image (fitted maps: the truth), stored in one file as `classify --dataset` stores them
    from workbench.autocontext import AutoContextForest
    from workbench.guided import GuidedForest, guided_labels, text_sha256
    from workbench.overlay import overlay
    from workbench.parse import save_classifier

    wb.open_scene("facade")
    scene = wb.state.scene
    imgs = [scene.image, scene.image[:, ::-1].copy()]
    maps = [scene.truth_labels.astype(np.uint8), scene.truth_labels[:, ::-1].astype(np.uint8)]
    targets = [m.astype(np.int64) for m in maps]
    chain = AutoContextForest(scene.labels, folds=2, per_class=300, n_estimators=6, stages=2)
    held = chain.fit_held_out(imgs, targets)
    stage = GuidedForest(scene.labels, per_class=300, n_estimators=6, grammar="facade.psml",
                         grammar_sha256=text_sha256(scene.grammar.source))  # fmt: skip
    stage.fit(imgs, targets, held, maps, chain.chain[0].features)
    save_classifier(chain, wb.root / "learned.joblib", {"classifier": "autocontext"}, stage)
    other = GuidedForest(scene.labels, grammar="house.psml", grammar_sha256=text_sha256("grammar House {}"),
                         forest=stage.forest)  # fmt: skip
    save_classifier(chain, wb.root / "elsewhere.joblib", {"classifier": "autocontext"}, other)

    said = wb.apply_classifier("learned.joblib")
    assert "The *guided* view shows its learned guided stage" in said, said
    wait_for(lambda: wb.label_map is not None)
    lm = wb.label_map
    shown = wb.state.shown
    f1 = chain.chain[0].features(shown.image)
    learned = stage.predict(f1, chain.predict_proba(shown.image, features=f1), lm)
    fusion = guided_labels(shown.likelihood.prob, lm)
    assert (learned != fusion).mean() > 0.001  # the two are told apart below
    wb.view_mode = "guided"
    np.testing.assert_array_equal(wb.view_image(), overlay(shown.image, learned, shown.labels))
    # the energy never waits for that view (a forest pass a θ): with the view's worker held in
    # the stage (its cache's lock taken here), a new θ is still derived, scored and shown
    wb.rerender()
    wait_for(lambda: wb._renderer.idle.is_set() and wb.images_idle.is_set())
    drawn, before = wb.current_view, wb.last_energy
    np.testing.assert_array_equal(drawn, overlay(shown.image, learned, shown.labels))
    p = wb.objective.params
    theta = wb.theta.copy()
    theta[0] += 0.1 * (p.upper[0] - p.lower[0]) * (1 if theta[0] < (p.lower[0] + p.upper[0]) / 2 else -1)
    with wb.guide._lock:
        wb.request(theta)
        wait_for(lambda: wb.last_energy != before and f"**Energy** {wb.last_energy:.1f}" in wb.panels._energy.content)
        assert not np.array_equal(wb.label_map, lm)
        time.sleep(0.3)
        assert wb.current_view is drawn  # the overlay waits, the readout did not
    lm = wb.label_map
    wait_for(lambda: wb.images_idle.is_set() and wb.current_view is not drawn)
    np.testing.assert_array_equal(wb.current_view, overlay(shown.image, stage.predict(f1, chain.predict_proba(
        shown.image, features=f1), lm), shown.labels))  # fmt: skip
    # other likelihoods (painted ones, here set directly): the fusion of those
    prob = shown.likelihood.prob.copy()
    prob[:, :40] = prob[:, :40][::-1]
    assert wb.set_likelihood(prob, wb.state.serial, scribbles=True)
    now = wb.state.shown
    np.testing.assert_array_equal(wb.view_image(), overlay(now.image, guided_labels(now.likelihood.prob, lm), now.labels))
    # a stage trained for another grammar is said so and not used
    said = wb.apply_classifier("elsewhere.joblib")
    assert "learned guided stage is for house.psml, not this grammar" in said, said
    now = wb.state.shown
    np.testing.assert_array_equal(wb.view_image(), overlay(now.image, guided_labels(now.likelihood.prob, lm), now.labels))
    wb.view_mode = "labels"
    for name in ("learned.joblib", "elsewhere.joblib"):  # (the root is the module's: other tests list it)
        (wb.root / name).unlink()
    wb.open_scene("three_blocks")


def _facade_with(prob):
    from dataclasses import replace

    from workbench.likelihood import from_probabilities
    from workbench.scene import load_scene

    scene = load_scene(DATASETS / "facade")
    return replace(scene, likelihood=from_probabilities(prob, scene.labels))


def _evidence(truth, n=3, sure=0.5):
    """p = ``sure`` for the label ``truth`` says, the rest shared by the other labels."""
    p = np.full((n, *truth.shape), (1 - sure) / (n - 1), np.float32)
    np.put_along_axis(p, truth[None].astype(np.int64), sure, 0)
    return p


def test_the_guided_and_instances_views_show_those_segmentations_of_the_fitted_labels():
    # the facade scene (background, wall, window), 640×480; a hand-drawn "fitted" map: wall with
    # one window at rows 100–139, columns 200–259
    from workbench.energy import EnergyFunction
    from workbench.overlay import overlay
    from workbench.viewer.drawing import instance_labels, view_image

    lm = np.ones((480, 640), np.uint8)
    lm[100:140, 200:260] = 2
    # instances: the window's evidence sits 8 rows lower, past the reach (1 % of 480 rows: 5), so
    # the window moves down 5 rows, to neither the map nor the evidence; a window in the evidence
    # only (no instance in the map) is not made
    ev = lm.copy()
    ev[100:140] = 1
    ev[108:148, 200:260] = 2
    ev[300:340, 400:440] = 2
    scene = _facade_with(_evidence(ev))
    got = view_image(scene, EnergyFunction(scene.likelihood), lm, "instances")
    want = np.ones_like(lm)
    want[105:145, 200:260] = 2
    np.testing.assert_array_equal(got, overlay(scene.image, want, scene.labels))
    # guided: evidence agreeing with the map (0.5) but sure of a window (0.95 against 0.025) in a
    # square the map calls wall, far from its window: there the evidence outweighs the prior
    # (log 38 against 0.25 · log 8 = 0.52); in another such square it leans to window only
    # slightly (0.40 against 0.35: log 8/7 = 0.13 < 0.52), and the map's wall stands
    prob = _evidence(lm)
    prob[:, 300:340, 400:440] = np.array([0.025, 0.025, 0.95], np.float32)[:, None, None]
    prob[:, 300:340, 100:140] = np.array([0.25, 0.35, 0.40], np.float32)[:, None, None]
    want = lm.copy()
    want[300:340, 400:440] = 2
    scene = _facade_with(prob)
    got = view_image(scene, EnergyFunction(scene.likelihood), lm, "guided")
    np.testing.assert_array_equal(got, overlay(scene.image, want, scene.labels))
    assert (prob.argmax(0)[300:340, 100:140] == 2).all()  # what the evidence alone would say
    assert instance_labels(scene.labels) and not instance_labels(("background", "block", "roof"))


def test_strokes_trained_on_one_photo_never_become_another_photos_likelihoods(wb, monkeypatch):
    """A view switch while the strokes' classifier trains: its result is of the old photo and is
    dropped (it used to replace the new photo's likelihoods). Likewise for an upload of scribbles
    trained while the photo changed."""
    from workbench.viewer.brush import Stroke

    wb.open_scene("mug_views")
    names = wb.scene.view_names
    before = [v.likelihood for v in wb.scene.views]
    entered, go = threading.Event(), threading.Event()
    features = wb.brush.features

    def held(image, kind):  # the worker has read the front photo and its strokes: hold it here
        entered.set()
        assert go.wait(60)
        return features(image, kind)

    monkeypatch.setattr(wb.brush, "features", held)
    wb.brush.paint(Stroke(1, (100.0, 100.0), radius=20))
    wb.brush.paint(Stroke(0, (500.0, 400.0), radius=20))
    assert entered.wait(60)
    wb.show_view(names[1])
    go.set()
    wait_for(lambda: wb.brush.idle.is_set(), timeout=60)
    time.sleep(0.5)  # a late commit would land now
    assert all(v.likelihood is b for v, b in zip(wb.scene.views, before))  # nothing replaced
    monkeypatch.setattr(wb.brush, "features", features)
    # and the same strokes on the photo now shown do train
    wb.brush.paint(Stroke(1, (100.0, 100.0), radius=20))
    wb.brush.paint(Stroke(0, (500.0, 400.0), radius=20))
    # settled: the second stroke's training may run again after the first commit
    wait_for(lambda: wb.brush.idle.is_set() and wb.scene.views[1].likelihood is not before[1], timeout=60)
    assert wb.brush.idle.wait(60) and wb.scene.views[0].likelihood is before[0]
    # an uploaded scribble file trained on the back photo while the front one is brought back
    import workbench.classify as classify
    from workbench.classify import scribble_palette
    from workbench.io import image_bytes

    now = [v.likelihood for v in wb.scene.views]
    cam = wb.state.shown.camera
    scr = np.zeros((cam.height, cam.width, 4), np.uint8)
    pal = scribble_palette(wb.scene.labels)
    scr[80:120, 80:120, :3], scr[380:420, 480:520, :3] = pal[1], pal[0]
    scr[80:120, 80:120, 3] = scr[380:420, 480:520, 3] = 255
    def then_show(fn, view):  # ``fn``, then another photo shown before its result is used
        def wrapped(*a, **kw):
            out = fn(*a, **kw)
            wb.show_view(view)
            return out

        return wrapped

    monkeypatch.setattr(classify, "classify_scribbles", then_show(classify.classify_scribbles, names[0]))
    wb.panels._upload_scribbles(SimpleNamespace(name="s.png", content=image_bytes(scr)))
    assert all(v.likelihood is b for v, b in zip(wb.scene.views, now))
    assert "not used: another photo or scene is shown" in wb.panels._scene_msg.content
    # and one label's likelihood, read while the view switches back
    import workbench.io as io

    monkeypatch.setattr(io, "gray01", then_show(io.gray01, names[1]))
    layer = image_bytes(np.full(scr.shape[:2], 200, np.uint8))
    wb.panels._upload_likelihood(SimpleNamespace(name="body.png", content=layer))
    assert all(v.likelihood is b for v, b in zip(wb.scene.views, now))
    assert "Likelihood `body.png` not used" in wb.panels._scene_msg.content
    wb.open_scene("three_blocks")


def test_clearing_or_undoing_the_strokes_puts_the_photos_own_likelihoods_back(wb):
    """Strokes of two labels train a classifier whose likelihoods replace the photo's; Clear (or
    undoing to one label) left them in place while the status still described the erased strokes.
    Now the likelihoods from before painting come back, and the status says so."""
    from workbench.viewer.brush import Stroke

    wb.open_scene("three_blocks")
    own = wb.scene.likelihood
    truth = wb.scene.truth_labels

    def paint_two():
        for k in (1, 2):
            ys, xs = np.nonzero(truth == k)
            wb.brush.paint(Stroke(k, (xs[len(xs) // 2] + 0.5, ys[len(ys) // 2] + 0.5), radius=4.0))
        wait_for(lambda: wb.brush.idle.is_set() and wb.scene.likelihood is not own, timeout=60)

    paint_two()
    e_painted = wb.objective.energy(wb.theta)
    wb.brush.clear()
    wait_for(lambda: wb.scene.likelihood is own, timeout=60)
    assert wb.panels._paint_msg.content == "No strokes left. The likelihoods from before painting are back."
    assert wb.objective.energy(wb.theta) != e_painted
    paint_two()
    assert wb.brush.undo()  # one label left: no classifier
    wait_for(lambda: wb.scene.likelihood is own, timeout=60)
    msg = wb.panels._paint_msg.content
    assert msg.startswith("Painted ") and msg.endswith("paint a second label to classify. The likelihoods from "
                                                       "before painting are back.")  # fmt: skip
    assert wb.brush.undo()
    wb.brush.idle.wait(60)
    assert wb.scene.likelihood is own
    wb.open_scene("three_blocks")
