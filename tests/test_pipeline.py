"""Camera, OSMesa label renders, likelihoods, energy, descent and the scene loader, for real."""

import json

import numpy as np
import pytest
from conftest import DATASETS, GRAMMARS, scene_copy
from psml_util import derive

from workbench.camera import Camera, camera_from_dict
from workbench.cli import main
from workbench.energy import EnergyFunction
from workbench.fit import fit, objective_for
from workbench.likelihood import from_probabilities
from workbench.psml import Grammar, PSMLError
from workbench.render import default_renderer
from workbench.scene import load_scene

CAM = Camera.look_at([6.0, 5.0, 9.0], [1.0, 0.5, 1.0], width=160, height=120, yfov_deg=50)


@pytest.fixture(scope="module", params=["gl", "pyrender"])
def renderer(request):
    r = default_renderer(request.param)
    r.backend = request.param
    yield r
    r.close()


def test_mask_matches_hand_projection_of_box_corners(renderer):
    m = derive('Axiom::i("box", {2, 1, 2}){a};')
    lm = renderer.render(m, CAM, {"a": 1})
    corners = np.array([[x, y, z] for x in (0, 2) for y in (0, 1) for z in (0, 2)], float)
    px, depth = CAM.project(corners)
    assert (depth > 0).all()
    ys, xs = np.nonzero(lm == 1)
    # the silhouette's extent is the projected corners' extent, to within a pixel
    assert abs(xs.min() - px[:, 0].min()) <= 1 and abs(xs.max() + 1 - px[:, 0].max()) <= 1
    assert abs(ys.min() - px[:, 1].min()) <= 1 and abs(ys.max() + 1 - px[:, 1].max()) <= 1
    # a projected point well inside the top face is covered, one far outside is not
    ((u, v),), _ = CAM.project(np.array([[1.0, 1.0, 1.0]]))
    assert lm[int(v), int(u)] == 1 and lm[0, 0] == 0


def test_one_pass_gives_every_label_with_occlusion(renderer):
    # b sits in front of a (nearer the camera): a's mask loses what b hides; void never drawn
    m = derive('Axiom::i("box", {2, 2, 3}) split("z", {1, 1, 1}){a, b, c}; c::void(){j3d.terminal};')
    lm = renderer.render(m, CAM, {"a": 1, "b": 2})
    alone = renderer.render(derive('Axiom::i("box", {2, 2, 1}){a};'), CAM, {"a": 1})
    assert set(np.unique(lm)) == {0, 1, 2}
    assert (lm == 1).sum() < (alone == 1).sum()
    assert ((lm == 1) <= (alone == 1)).all()


def test_vertex_update_in_place_gives_same_map_as_fresh_renderer(renderer):
    a = derive('Axiom::i("box", {2, 1, 2}){a};')
    b = derive('Axiom::i("box", {2.5, 1.5, 1}){a};')
    renderer.render(a, CAM, {"a": 1})
    uploads = renderer.uploads
    in_place = renderer.render(b, CAM, {"a": 1})
    assert renderer.uploads == uploads  # same triangle count: vertex data re-sent only
    fresh = default_renderer(renderer.backend)
    np.testing.assert_array_equal(in_place, fresh.render(b, CAM, {"a": 1}))
    fresh.close()


@pytest.mark.parametrize("grammar", ["facade", "silo"])
def test_gl_backend_matches_pyrender_scene_render(grammar):
    # the fast backend must give pyrender's label map (up to z-fighting of coplanar faces)
    model = Grammar.from_file(GRAMMARS / f"{grammar}.psml").derive()
    lo, hi = model.bounds()
    cam = Camera.look_at(hi + (hi - lo) * [0.6, 0.3, 1.2], (lo + hi) / 2, width=320, height=240)
    ids = {lab: k + 1 for k, lab in enumerate(model.labels)}
    gl, pr = default_renderer("gl"), default_renderer("pyrender")
    for c in (cam, cam.scaled(0.5), cam):  # a viewport change and back
        a, b = gl.render(model, c, ids), pr.render(model, c, ids)
        assert len(np.unique(a)) == len(model.labels) + 1
        assert (a != b).mean() < 1e-3
    empty = gl.render(derive('Axiom::i("box", {1, 1, 1}){a}; a::void(){j3d.terminal};'), cam, {"a": 1})
    assert not empty.any()
    gl.close(), pr.close()
    with pytest.raises(ValueError, match="unknown renderer"):
        default_renderer("vulkan")


def test_camera_errors_and_intrinsics():
    with pytest.raises(PSMLError, match="same point"):
        camera_from_dict({"width": 10, "height": 10, "eye": [1, 1, 1], "target": [1, 1, 1]})
    with pytest.raises(PSMLError, match="parallel"):
        camera_from_dict({"width": 10, "height": 10, "eye": [0, 5, 0], "target": [0, 0, 0]})
    with pytest.raises(PSMLError, match="yfov"):
        camera_from_dict({"width": 10, "height": 10, "eye": [0, 0, 5], "target": [0, 0, 0],
                          "yfov_deg": 0})  # fmt: skip
    cam = camera_from_dict({"width": 100, "height": 50, "fx": 80, "fy": 80, "cx": 40, "cy": 20,
                            "eye": [0, 0, 5], "target": [0, 0, 0]})  # fmt: skip
    ((u, v),), _ = cam.project(np.array([[0.0, 0.0, 0.0]]))
    assert (u, v) == (40, 20)


def test_energy_matches_a_direct_loop():
    rng = np.random.default_rng(0)
    prob = rng.uniform(0, 1, (3, 5, 4)).astype(np.float32)
    lik = from_probabilities(prob, ("background", "a", "b"), eps=1e-3)
    lm = rng.integers(0, 3, (5, 4)).astype(np.uint8)
    direct = sum(-np.log(max(prob[lm[y, x], y, x], 1e-3)) for y in range(5) for x in range(4))
    rep = EnergyFunction(lik).report(lm)
    assert rep.total == pytest.approx(direct, rel=1e-5)
    assert sum(rep.per_label.values()) == pytest.approx(direct, rel=1e-5)
    assert sum(rep.pixels.values()) == 20


@pytest.fixture(scope="module")
def three_blocks():
    return load_scene(DATASETS / "three_blocks")


def test_descent_lowers_energy(three_blocks):
    obj = objective_for(three_blocks)
    res = fit(three_blocks, "gd", objective=obj, max_iter=5, gradient="fd")
    es = [h.energy for h in res.history]
    assert es[-1] < es[0] * 0.9
    # the paper's cost: one evaluation at θ0, then per iteration one per free parameter and one step
    iters, free = len(es) - 1, int(obj.params.free.sum())
    assert res.evaluations == 1 + iters * (free + 1)
    # an unchanged model is not rendered again; the report of θ0 at the end is one render more
    assert 0 < res.renders <= res.evaluations + 1


def test_exact_descent_takes_one_render_a_step(three_blocks):
    obj = objective_for(three_blocks)
    res = fit(three_blocks, "gd", objective=obj, max_iter=5)
    es = [h.energy for h in res.history]
    assert es[-1] < es[0] * 0.9
    # θ0 has a repeat-free grammar: no step needs the finite-difference fallback
    assert res.evaluations == len(es) and res.renders <= len(es) + 1


def test_lbfgs_recovers_three_blocks(three_blocks):
    res = fit(three_blocks, "lbfgs")
    got = three_blocks.parameters.as_dict(res.theta)
    for k, v in three_blocks.truth_params.items():
        assert got[k] == pytest.approx(v, rel=0.02), k
    assert res.renders < 300


def test_closing_lbfgs_stops_its_thread(three_blocks):
    """Closed after the first step, or one or two steps before SciPy ends (when the worker is
    handing over its last iterate or its end), the searcher returns and leaves no thread."""
    import threading
    import time

    from workbench.optimize import make_optimizer

    obj = objective_for(three_blocks).scaled(0.25)  # a quick problem; the thread logic is the same
    n = len(list(make_optimizer("lbfgs").iterate(obj, obj.params.values)))
    for keep in sorted({2, n - 2, n - 1}):
        steps = make_optimizer("lbfgs").iterate(obj, obj.params.values)
        for _ in range(keep):
            next(steps)
        time.sleep(0.5)  # the worker runs ahead and waits to hand over the next iterate
        closer = threading.Thread(target=steps.close)
        closer.start()
        closer.join(timeout=20)
        assert not closer.is_alive(), f"close after {keep} of {n} iterations hangs"
        assert not any(t.name == "lbfgs" for t in threading.enumerate())


def test_fit_command_recovers_three_blocks(tmp_path):
    out = tmp_path / "fit"
    assert main(["fit", str(DATASETS / "three_blocks"), "--method", "gd", "--quiet",
                 "--out", str(out)]) == 0  # fmt: skip
    for name in (
        "result.json",
        "params.properties",
        "labels.png",
        "masks/background.png",
        "masks/south.png",
        "overlay.png",
        "energy.csv",
        "energy.png",
        "model.glb",
    ):
        assert (out / name).is_file(), name
    doc = json.loads((out / "result.json").read_text())
    assert max(doc["truth"]["error_pct"].values()) < 2.0
    assert doc["energy"] < doc["initial_energy"] and doc["truth"]["pixel_accuracy"] > 0.98
    for key in ("method", "params", "initial_params", "iterations", "evaluations", "renders",
                "seconds", "history"):  # fmt: skip
        assert key in doc


def test_render_command_writes_masks_and_energy(tmp_path):
    assert main(["render", str(DATASETS / "three_blocks"), "--set", "building.width=11",
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    doc = json.loads((tmp_path / "energy.json").read_text())
    assert doc["params"]["building.width"] == 11 and doc["energy"] > 0
    assert {"background", "south", "north", "east"} <= set(doc["per_label"])


def test_scene_load_errors(tmp_path, capsys):
    with pytest.raises(PSMLError, match="scene file not found"):
        load_scene(tmp_path / "nope.toml")
    d = scene_copy(tmp_path)
    toml = (d / "scene.toml").read_text()
    (d / "scene.toml").write_text(toml.replace("likelihood/east.png", "likelihood/missing.png"))
    with pytest.raises(PSMLError, match="missing file"):
        load_scene(d)
    (d / "scene.toml").write_text(toml.replace('east = "likelihood/east.png"\n', ""))
    with pytest.raises(PSMLError, match="east are rendered by the grammar but have no likelihood"):
        load_scene(d)
    from PIL import Image

    Image.new("L", (10, 10)).save(d / "likelihood" / "east.png")
    (d / "scene.toml").write_text(toml)
    with pytest.raises(PSMLError) as info:
        load_scene(d)
    assert "east.png" in info.value.file and "10×10" in info.value.message
    assert main(["render", str(d), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {d / 'likelihood' / 'east.png'}: likelihood image for 'east' is 10×10, the camera is")
    assert not (tmp_path / "o").exists()


def test_synth_writes_a_loadable_scene(tmp_path):
    cam = tmp_path / "cam.toml"
    cam.write_text('[camera]\nwidth = 96\nheight = 72\nyfov_deg = 30\neye = [20.0, 8.0, 22.0]\n'
                   'target = [5.0, 2.0, 4.0]\n')  # fmt: skip
    assert main(["synth", str(GRAMMARS / "house.psml"), "--truth", str(GRAMMARS / "house.properties"),
                 "--camera", str(cam), "--blob-radius", "4", "--out", str(tmp_path / "house")]) == 0  # fmt: skip
    scene = load_scene(tmp_path / "house")
    assert scene.labels[0] == "background" and set(scene.labels) >= {"wall", "roof"}
    assert scene.image.shape == (72, 96, 3)
    # synth renders its truth with pyrender; the GL renderer, given the truth θ, must agree
    truth = scene.grammar.derive(scene.truth_params)
    gl = default_renderer("gl").render(truth, scene.camera, scene.label_ids)
    assert (gl == scene.truth_labels).mean() > 0.995
    # the shaded photo shows the sky where the truth is background and the model elsewhere
    sky = np.array([0.62, 0.74, 0.86]) * 255
    dist = np.linalg.norm(scene.image.astype(float) - sky, axis=2)
    bg = scene.truth_labels == 0
    assert np.median(dist[bg]) < 15 and np.median(dist[~bg]) > 40
    # each painted likelihood marks its own label far more than the others
    for k in range(len(scene.labels)):
        painted = scene.likelihood.prob[k] > 0.5
        assert painted[scene.truth_labels == k].mean() > 4 * painted[scene.truth_labels != k].mean()
