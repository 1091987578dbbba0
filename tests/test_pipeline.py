"""Camera, OSMesa label renders, likelihoods, energy, descent and the scene loader, for real."""

import itertools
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


def test_the_gl_renderer_draws_the_faces_that_face_the_camera():
    # back faces are culled: a box is seen from outside whichever side the camera is on, and a
    # camera inside it sees out through its walls (a wrong winding would show the walls inside)
    model = derive('Axiom::i("box", {1, 1, 1}){a}; a::{j3d.terminal};')
    r = default_renderer("gl")
    for eye in ([0.5, 0.5, 3.0], [0.5, 0.5, -2.0], [3.0, 0.5, 0.5], [0.5, 4.0, 0.6]):
        lm = r.render(model, Camera.look_at(eye, [0.5, 0.5, 0.5], width=32, height=24), {"a": 1})
        assert lm[12, 16] == 1 and lm[0, 0] == 0
    inside = r.render(model, Camera.look_at([0.5, 0.5, 0.5], [0.5, 0.5, -1.0], width=32, height=24), {"a": 1})
    assert not inside.any()
    r.close()


def test_a_batch_of_frames_is_each_frame_rendered_alone(monkeypatch):
    # K models through K cameras in one pass are the K maps each gives alone; the silo has
    # curved pieces (meshed one by one) beside its boxes, so the batch's draw order is tested
    from workbench.render import gl_backend

    g = Grammar.from_file(GRAMMARS / "silo.psml")
    ps = g.parameters
    rng = np.random.default_rng(3)
    thetas = [ps.lower + rng.uniform(0.3, 0.7, len(ps)) * (ps.upper - ps.lower) for _ in range(7)]
    models = g.derive_many([ps.as_dict(t) for t in thetas])
    models.append(derive('Axiom::i("box", {1, 1, 1}){a}; a::void(){j3d.terminal};'))  # nothing drawn
    lo, hi = models[0].bounds()
    cams = [Camera.look_at(hi + (hi - lo) * [0.6 + 0.1 * k, 0.3, 1.2], (lo + hi) / 2, width=96, height=72)
            for k in range(len(models))]  # fmt: skip
    ids = {lab: k + 1 for k, lab in enumerate(models[0].labels)}
    r = default_renderer("gl")
    alone = np.stack([r.render(m, c, ids) for m, c in zip(models, cams)])
    assert len(np.unique(alone[0])) == len(ids) + 1 and not alone[-1].any()
    np.testing.assert_array_equal(r.render_models(models, cams, ids), alone)
    # a batch longer than the layers that fit is drawn in chunks, with the same maps
    monkeypatch.setattr(gl_backend, "_MAX_BATCH_BYTES", 3 * 8 * 96 * 72)
    np.testing.assert_array_equal(r.render_models(models, cams, ids), alone)
    # and the gradient's id pass, another target, shows the same labels
    np.testing.assert_array_equal(r.render_ids(models[2], cams[2], ids)[0], alone[2])
    with pytest.raises(ValueError, match="one image size"):
        r.render_models(models[:2], [cams[0], cams[1].scaled(0.5)], ids)
    r.close()


def test_energies_of_a_batch_are_each_energy(tmp_path):
    # Objective.energies renders the batch in one pass: the same E as one θ at a time, to the bit
    for name in ("three_blocks", "mug_views"):
        obj = objective_for(load_scene(DATASETS / name / "scene.toml"))
        ps = obj.params
        thetas = [ps.values + 0.01 * np.sin(k + np.arange(len(ps))) * (ps.upper - ps.lower) for k in range(5)]
        renders = obj.renders
        batch = obj.energies(thetas)
        assert obj.renders - renders == 5 * len(getattr(obj, "parts", [obj]))
        assert list(batch) == [obj.energy(t) for t in thetas]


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


@pytest.mark.parametrize("supersample", [1, 2])
def test_lbfgs_recovers_three_blocks(three_blocks, supersample):
    res = fit(three_blocks, "lbfgs", supersample=supersample)
    got = three_blocks.parameters.as_dict(res.theta)
    for k, v in three_blocks.truth_params.items():
        assert got[k] == pytest.approx(v, rel=0.02), k
    assert res.renders < 300
    # what it descended, from its first entry to its last: the area-weighted energy at that
    # supersampling, rendered apart
    plain = objective_for(three_blocks)
    for h in (res.history[0], res.history[-1]):
        assert h.energy == pytest.approx(plain.supersampled_energy(h.theta, supersample), rel=1e-12)


def test_gd_descends_the_supersampled_energy_when_asked(three_blocks):
    res = fit(three_blocks, "gd", max_iter=3, supersample=2)
    plain = objective_for(three_blocks)
    assert res.supersample == 2 and res.history[-1].renders == len(res.history)  # one (2 × 2) render a step
    for h in res.history:
        assert h.energy == pytest.approx(plain.supersampled_energy(h.theta, 2), rel=1e-12)
        assert h.energy != pytest.approx(plain.energy(h.theta), rel=1e-9)  # not the plain E
    from workbench.optimize import make_optimizer

    for bad in (0, 9, 1.5):
        for method in ("lbfgs", "gd"):  # refused when made, not from the search's thread
            with pytest.raises(ValueError, match=r"supersample must be a whole number in 1\.\.8"):
                make_optimizer(method, supersample=bad)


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


def _serial_compass(obj, u, e, free, seed, step, step_min):
    """The compass search written out one evaluation at a time (the searcher evaluates each
    step's moves as one batch and must take the same path)."""
    ps, rng, path, diagonal = obj.params, np.random.default_rng(seed + 7), [], 0
    while step >= step_min:
        improved = False
        for i in free:
            for sign in (1.0, -1.0):
                v = u.copy()
                v[i] = np.clip(v[i] + sign * step, 0.0, 1.0)
                if not improved and v[i] != u[i] and (ev := obj.energy(ps.from_unit(v))) < e - 1e-12:
                    u, e, improved = v, ev, True
        if not improved:
            for _ in range(2 * len(free)):
                d = rng.choice([-1.0, 0.0, 1.0], len(free))
                v = u.copy()
                v[free] = np.clip(v[free] + step * d, 0.0, 1.0)
                if (ev := obj.energy(ps.from_unit(v))) < e - 1e-12:
                    u, e, improved, diagonal = v, ev, True, diagonal + 1
                    break
        step = min(2 * step, 0.02) if improved else step / 2
        path.append((u, e))
    return path, diagonal


def _compass_start(scene):
    """A quarter-resolution objective, its free coordinates and a start off θ0 with its E."""
    obj = objective_for(scene).scaled(0.25)
    ps = obj.params
    u0 = np.clip(ps.to_unit(ps.values) + 0.08 * np.sin(np.arange(len(ps))), 0, 1)
    return obj, ps, np.flatnonzero(ps.free), u0, obj.energy(ps.from_unit(u0))


def test_batched_compass_search_takes_the_serial_path(three_blocks):
    from workbench.optimize.cmaes import CoarseToFineCMA

    obj, ps, free, u0, e0 = _compass_start(three_blocks)
    searcher = CoarseToFineCMA(seed=3, pattern_min=2e-3)
    emit = lambda u, e: (type("R", (), {"theta": ps.from_unit(u), "energy": e})(), e)  # noqa: E731
    got = [(ps.to_unit(r.theta), r.energy) for r in searcher._pattern(obj, u0, e0, free, emit)]
    want, diagonal = _serial_compass(obj, u0, e0, free, 3, 0.02, 2e-3)
    # two diagonal moves succeed on the way: the random directions after the first must match
    assert len(got) == len(want) > 5 and want[-1][1] < e0 and diagonal == 2
    for (ug, eg), (uw, ew) in zip(got, want):
        np.testing.assert_allclose(ug, uw, rtol=0, atol=1e-15)
        assert eg == ew


def test_compass_combine_takes_every_coordinates_better_move(three_blocks):
    # pattern_pick="combine" (bench artdeco's FIT): each coordinate's improving axis move of
    # larger gain, all at once, when that beats the best single move; checked by a direct loop
    # of single evaluations
    from workbench.optimize.cmaes import CoarseToFineCMA

    obj, ps, free, u0, e0 = _compass_start(three_blocks)
    moves = [np.where(np.arange(len(u0)) == i, np.clip(u0[i] + s * 0.02, 0, 1), u0) for i in free for s in (1, -1)]
    es = np.array([obj.energy(ps.from_unit(m)) for m in moves])
    want = u0.copy()
    for i in free:
        mine = [k for k, m in enumerate(moves) if m[i] != u0[i] and es[k] < e0]
        if mine:
            want[i] = moves[min(mine, key=lambda k: es[k])][i]
    e_want = obj.energy(ps.from_unit(want))
    assert (want != u0).sum() >= 2 and e_want < es.min() < e0  # the combined move wins here
    got, e_got = CoarseToFineCMA._combined(obj, moves, e0, u0)
    np.testing.assert_array_equal(got, want)
    assert e_got == e_want
    # a whole compass search that combines: never uphill, and its first step the combined move
    emit = lambda u, e: (type("R", (), {"theta": ps.from_unit(u), "energy": e})(), e)  # noqa: E731
    path = [r.energy for r in CoarseToFineCMA(seed=3, pattern_min=2e-3, pattern_pick="combine")._pattern(
        obj, u0, e0, free, emit)]  # fmt: skip
    assert path[0] == e_want and all(b <= a for a, b in itertools.pairwise(path))
    with pytest.raises(ValueError, match="pattern_pick is 'first' or 'combine', not 'best'"):
        CoarseToFineCMA(pattern_pick="best")


class _Analytic:
    """E(u) written out, on the unit box (``from_unit`` the identity): a hand-worked case for the
    compass search's arithmetic, counting its single and batched evaluations."""

    def __init__(self, e):
        self.e, self.calls = e, {"energy": 0, "energies": 0}
        self.params = type("P", (), {"from_unit": staticmethod(lambda u: np.asarray(u, float))})()

    def energy(self, u):
        self.calls["energy"] += 1
        return self.e(u)

    def energies(self, us):
        self.calls["energies"] += 1
        return np.array([self.e(u) for u in us])


def test_compass_combine_by_hand():
    from workbench.optimize.cmaes import CoarseToFineCMA

    def f(x, coupled=False):  # x0 improves both ways (−0.1 up, −0.2 down); x1 wants 0.85, x2 0.7
        f0 = -(x[0] - 0.5) if x[0] >= 0.5 else -2 * (0.5 - x[0])
        return f0 + (x[1] - 0.85) ** 2 + (x[2] - 0.7) ** 2 + (1.0 if coupled and x[0] < 0.45 and x[2] > 0.55 else 0.0)

    def moves(u):  # ±0.1 on each coordinate, a clipped one left out, as the search builds them
        out = []
        for i in range(3):
            for sign in (1, -1):
                v = u.copy()
                v[i] = np.clip(v[i] + sign * 0.1, 0, 1)
                if v[i] != u[i]:
                    out.append(v)
        return out

    u = np.array([0.5, 1.0, 0.5])  # x1 at its bound: its + move is not there
    e = f(u)
    obj = _Analytic(f)
    v, ev = CoarseToFineCMA._combined(obj, moves(u), e, u)
    # x0 down (gain 0.2 beats 0.1 up), x1 down (0.0225 → 0.0025), x2 up (0.04 → 0.01), all at once
    np.testing.assert_allclose(v, [0.4, 0.9, 0.6], atol=1e-15)
    assert ev == pytest.approx(-0.2 + 0.05**2 + 0.1**2) and obj.calls == {"energy": 1, "energies": 1}
    # coupled so that the three together cost 1 more: the best single move (x0 down) instead
    obj = _Analytic(lambda x: f(x, coupled=True))
    v, ev = CoarseToFineCMA._combined(obj, moves(u), e, u)
    np.testing.assert_allclose(v, [0.4, 1.0, 0.5], atol=1e-15)
    assert ev == pytest.approx(-0.2 + 0.15**2 + 0.2**2)
    # one coordinate helps (x2 up): its move, with no extra evaluation; none helps: (None, e)
    u = np.array([0.3, 0.85, 0.5])
    obj = _Analytic(lambda x: (x[0] - 0.3) ** 2 + (x[1] - 0.85) ** 2 + (x[2] - 0.7) ** 2)
    v, ev = CoarseToFineCMA._combined(obj, moves(u), obj.e(u), u)
    np.testing.assert_allclose(v, [0.3, 0.85, 0.6], atol=1e-15)
    assert obj.calls == {"energy": 0, "energies": 1}
    w = np.array([0.3, 0.85, 0.7])
    assert CoarseToFineCMA._combined(obj, moves(w), obj.e(w), w) == (None, obj.e(w))


def test_no_coarse_stage_when_it_has_no_evaluations(three_blocks):
    # coarse_evals=0 (bench artdeco's FIT: after the sweeps a wide CMA-ES found nothing better):
    # the first record after θ0 is the mid stage's end, whole; a coarse CMA-ES would report after
    # its first generation (13 evaluations for 7 parameters and fewer)
    from workbench.optimize.cmaes import CoarseToFineCMA

    obj = objective_for(three_blocks).scaled(0.25)
    recs = []
    for r in CoarseToFineCMA(coarse_evals=0, mid_evals=40, fine_rounds=0, pattern_min=0.01).iterate(
            obj, obj.params.values):  # fmt: skip
        recs.append(r)
        if len(recs) == 2:
            break
    assert recs[1].evaluations - recs[0].evaluations >= 40
    assert recs[1].energy <= recs[0].energy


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
                "seconds", "history", "supersample"):  # fmt: skip
        assert key in doc
    # the renders the search made: energy.csv's last row says the same (it said 2 fewer)
    last = (out / "energy.csv").read_text().splitlines()[-1].split(",")
    assert int(last[3]) == doc["renders"] and int(last[2]) == doc["evaluations"] and doc["supersample"] == 1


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


def test_derive_writes_the_model_file_and_says_so_beside_the_json(tmp_path, capsys):
    import trimesh

    house = str(GRAMMARS / "house.psml")
    assert main(["derive", house, "--set", "house.width=9", "--out", str(tmp_path / "h.glb")]) == 0
    out, err = capsys.readouterr()
    model = Grammar.from_file(house).derive({"house.width": 9.0})
    assert err == f"model → {tmp_path / 'h.glb'} ({len(model.visible)} visible terminals)\n"
    assert len(json.loads(out)["terminals"]) == len(model.visible)  # stdout: the JSON, as ever
    loaded = trimesh.load(tmp_path / "h.glb", force="scene")
    lo, hi = loaded.bounds
    np.testing.assert_allclose(hi[0] - lo[0], 9.0, atol=1e-6)  # the width set, in the file
    assert main(["derive", house]) == 0  # without --out: the JSON, as before
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["terminals"]) == len(Grammar.from_file(house).derive().visible)
