"""Learned likelihoods (scribbles → forest / GMM) and the Art-deco problems, on real images."""

import json

import numpy as np
import pytest
from conftest import DATASETS, ROOT, scribbles_from

from workbench import artdeco as A
from workbench.classify import UNLABELLED, classify_scribbles, make_classifier, scribble_targets
from workbench.cli import main
from workbench.fit import objective_for
from workbench.io import read_image
from workbench.scene import load_scene

FIXTURES = ROOT / "tests" / "fixtures" / "artdeco"


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A classifier trained by ``classify --dataset`` on fixture facades 1 and 2 (an auto-context
    chain and the learned guided stage after it, for artdeco_groups.psml) and stored; what the
    command printed. The parse and bench tests share it: training one takes most of a minute."""
    import contextlib
    import io

    path, said = tmp_path_factory.mktemp("clf") / "c.joblib", io.StringIO()
    with contextlib.redirect_stdout(said):
        rc = main(["classify", "--dataset", str(FIXTURES), "--facades", "1-2", "--quick", "--workers", "2",
                   "--save", str(path)])  # fmt: skip
    assert rc == 0, said.getvalue()
    return path, said.getvalue()


@pytest.fixture(scope="module")
def three_blocks():
    scene = load_scene(DATASETS / "three_blocks")
    return scene, scribbles_from(scene.truth_labels, scene.labels)


def test_scribble_colours_decode_to_labels(three_blocks):
    scene, scr = three_blocks
    t = scribble_targets(scr, scene.labels)
    painted = scr[..., 3] > 0
    assert (t[~painted] == UNLABELLED).all()
    np.testing.assert_array_equal(t[painted], scene.truth_labels[painted])
    black = scr.copy()
    black[..., :3] = 0  # opaque black is "no stroke"
    assert (scribble_targets(black, scene.labels) == UNLABELLED).all()
    with pytest.raises(ValueError, match="colour image"):
        scribble_targets(scr[..., 0], scene.labels)


@pytest.mark.parametrize("kind, floor", [("forest", 0.9), ("gmm", 0.8)])
def test_classifier_from_scribbles_segments_the_photo(three_blocks, kind, floor):
    scene, scr = three_blocks
    prob, _ = classify_scribbles(scene.image, scr, scene.labels, kind)
    assert prob.shape == (len(scene.labels), *scene.image.shape[:2])
    np.testing.assert_allclose(prob.sum(0), 1.0, atol=1e-4)
    acc = (prob.argmax(0) == scene.truth_labels).mean()
    assert acc > floor, f"{kind} pixel accuracy {acc:.3f}"


def test_temperature_scaling_recovers_a_known_overconfidence():
    from workbench.classify import _fit_temperature, _temper

    rng = np.random.default_rng(0)
    q = rng.dirichlet(np.ones(4), 20000)  # the true class probabilities of 20,000 pixels
    y = np.array([rng.choice(4, p=row) for row in q])  # labels drawn from them
    for a in (0.5, 2.5):  # a classifier that reports q**a, renormalised: T = a undoes it
        p = _temper(q, 1 / a)
        assert _fit_temperature(p, y) == pytest.approx(a, rel=0.08)


def test_classifier_needs_two_labels(three_blocks):
    scene, scr = three_blocks
    one = scr.copy()
    one[scribble_targets(scr, scene.labels) != 1] = 0
    with pytest.raises(ValueError, match="at least two labels"):
        classify_scribbles(scene.image, one, scene.labels)
    with pytest.raises(ValueError, match="same image"):
        classify_scribbles(scene.image, scr[:-1], scene.labels)
    with pytest.raises(ValueError, match="unknown classifier"):
        make_classifier("svm", scene.labels)
    many = ("background", *(f"part{k}" for k in range(11)))  # ten cycled colours, eleven labels
    with pytest.raises(ValueError, match="more than the scribble colours can tell apart"):
        scribble_targets(scr, many)


def test_classify_cli_writes_a_scene_likelihood_folder(three_blocks, tmp_path, capsys):
    from PIL import Image

    scene, scr = three_blocks
    Image.fromarray(scr, "RGBA").save(tmp_path / "s.png")
    out = tmp_path / "lik"
    rc = main(["classify", str(DATASETS / "three_blocks" / "input.png"), "--scribbles", str(tmp_path / "s.png"),
               "--scene", str(DATASETS / "three_blocks"), "--classifier", "gmm", "--out", str(out)])  # fmt: skip
    assert rc == 0
    for lab in scene.labels:
        assert read_image(out / f"{lab}.png").shape == scene.image.shape[:2]
    assert json.loads((out / "classifier.json").read_text())["labels"] == list(scene.labels)
    assert main(["classify", str(DATASETS / "three_blocks" / "input.png"), "--scribbles",
                 str(tmp_path / "missing.png"), "--labels", "a,b", "--out", str(out)]) == 1  # fmt: skip
    assert f"error: {tmp_path / 'missing.png'}: image file not found" in capsys.readouterr().err


def test_frontal_camera_spans_the_facade_and_grammar_renders_every_class():
    img, lab = A.load_facade(FIXTURES, 1)
    h, w = lab.shape
    cam = A.frontal_camera(w, h)
    W, H = A.facade_size(w, h)
    px, _ = cam.project(np.array([[0, 0, A.THICKNESS], [W, H, A.THICKNESS]]))
    np.testing.assert_allclose(px, [[0, h], [w, 0]], atol=1e-6)
    prob = A.oracle_probabilities(lab)
    scene = A.Problem(1, img, lab, cam, (w, h)).scene(prob)
    lm = objective_for(scene).label_map(scene.parameters.values)
    assert (lm > 0).all()  # the facade fills the frame: no background
    assert set(np.unique(A.to_classes(lm))) == set(range(len(A.CLASSES)))


def test_twin_models_of_a_batch_render_once():
    # bays is rounded by the grammar: 3.1 and 3.3 bays make the same model, bit for bit, so a
    # batch renders it once; every θ still gets the E it gets alone
    img, lab = A.load_facade(FIXTURES, 1)
    h, w = lab.shape
    scene = A.Problem(1, img, lab, A.frontal_camera(w, h), (w, h)).scene(A.oracle_probabilities(lab))
    obj = objective_for(scene).scaled(0.25)
    ps = obj.params

    def at(**v):
        return ps.with_values({k.replace("_", "."): x for k, x in v.items()}).values

    thetas = [at(bays=3.1), at(bays=3.3), at(bays=4.0), at(bays=3.1, window_fill=0.5), at(bays=3.1)]
    first, twin = obj.models(thetas).distinct()
    assert list(twin) == [0, 0, 1, 2, 0] and list(first) == [0, 2, 3]
    alone = [objective_for(scene).scaled(0.25).energy(t) for t in thetas]
    renders = obj.renders
    assert list(obj.energies(thetas)) == alone and obj.renders - renders == 3
    assert alone[0] == alone[1] != alone[2]


def test_artdeco_grammar_puts_continuous_balconies_on_the_chosen_storeys():
    # worked by hand from artdeco.properties: a 309 × 641 photo is 4.8206 units wide; 5 storeys of
    # 1.1 above a 1.6 ground floor (the fifth the attic, at 6.0), 3 bays between 0.3 margins; a
    # storey's balcony runs from 0.1 to 0.3 above its floor (sill 0.3, heights 0.2 and a band's 0.25)
    g = A.grammar_for(309, 641, A.PLAIN)
    W = 10 * 309 / 641
    bay = (W - 0.6) / 3

    def balconies(lower, upper):
        out = []
        for t in g.derive({"band.lower": lower, "band.upper": upper}).terminals:
            if t.label == "balcony":
                np.testing.assert_allclose(t.axes, np.eye(3), atol=1e-12)
                out.append((*t.origin[:2], *(t.origin[:2] + t.size[:2])))
        return np.array(sorted(out, key=lambda b: (round(b[1], 6), b[0])))

    b = balconies(2, 1)  # the second storey from the bottom and the top one (the attic)
    floors = 1.6 + 1.1 * np.arange(5)
    want = []
    for k, y0 in enumerate(floors):
        if k in (1, 4):
            want.append((0.3, y0 + 0.05, W - 0.3, y0 + 0.3))
        else:
            want += [(0.3 + (j + 0.5) * bay - 0.325 * bay, y0 + 0.1, 0.3 + (j + 0.5) * bay + 0.325 * bay, y0 + 0.3)
                     for j in range(3)]  # fmt: skip
    np.testing.assert_allclose(b, np.array(want), atol=1e-9)
    assert len(balconies(0, 0)) == 15  # no band: a balcony under every window, the attic's too
    assert len(balconies(3, 2)) == 2 + 3 * 3  # the third from the bottom and the fourth (second from the top)


def test_perspective_warp_is_the_turned_cameras_view_of_the_plane():
    _, lab = A.load_facade(FIXTURES, 2)
    p = A.problem(FIXTURES, 2, perspective=True, yaw=30, pitch=10)
    assert p.valid.mean() > 0.4 and not p.valid.all()
    assert (p.truth[~p.valid] == 255).all()
    # the warped truth matches a render of a plane of known labels through the same camera:
    # project facade points to the turned view and read the warped truth there
    h, w = lab.shape
    W, H = A.facade_size(w, h)
    rng = np.random.default_rng(0)
    rc = rng.integers([5, 5], [h - 5, w - 5], size=(200, 2))
    world = np.stack([(rc[:, 1] + 0.5) / w * W, H - (rc[:, 0] + 0.5) / h * H, np.full(200, A.THICKNESS)], 1)
    px, depth = p.camera.project(world)
    assert (depth > 0).all()
    got = p.truth[px[:, 1].astype(int), px[:, 0].astype(int)]
    agree = (got == lab[rc[:, 0], rc[:, 1]]).mean()
    assert agree > 0.9  # nearest-pixel sampling differs only at label edges


def test_bench_artdeco_cli_on_a_fixture_facade(stored, tmp_path, capsys):
    # scored with the stored classifier (trained on facades 1 and 2 by the same train_guided the
    # bench's own training calls; that call inside `bench artdeco`, with auto-context, is run by
    # no test since 2026-12-21: it cost most of a minute, and the cross-validation test below
    # runs the bench's _train with a forest)
    from workbench.parse import load_classifier

    clf_path, out = stored[0], tmp_path / "doc.json"
    bench = ["bench", "artdeco", "--data", str(FIXTURES), "--limit", "1", "--workers", "1", "--quick",
             "--out", str(tmp_path / "img")]  # fmt: skip
    assert main([*bench, "--classifier", str(clf_path), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["images"] == 1 and doc["split"] == "test" and doc["settings"]["quick"]
    assert doc["settings"]["guided"] == "learned"  # the file's own stage: the bench fits artdeco_groups.psml
    assert doc["settings"]["classifier"]["guided_fit"]["scale"] == 0.25  # its fits were classify --quick's
    assert doc["settings"]["classifier"]["file"] == str(clf_path) and doc["settings"]["train"] == [1, 2]
    assert doc["settings"]["classifier"]["facades"] == [1, 2]
    # its classifier row is that classifier's accuracy on facade 50, counted here directly
    clf = load_classifier(clf_path)
    img50, lab50 = A.load_facade(FIXTURES, 50)
    direct = (A.to_classes(clf.predict_proba(img50).argmax(0)) == lab50)[lab50 < 255].mean()
    assert doc["classifier"]["pixel_accuracy_pooled"] == pytest.approx(direct, abs=1e-9)
    rows = ("classifier", "grammar", "instances", "guided", "oracle", "oracle_instances", "perspective")
    acc = {v: doc[v]["pixel_accuracy_pooled"] for v in rows}
    # trained on two photos, auto-context's last stage already beats its first on a held-out
    # facade; the grammar fitted to the truth itself does better than either (the quick fit to
    # the likelihoods is a smoke run: no order is claimed for it)
    assert acc["oracle"] > acc["classifier"] > doc["classifier"]["stage1"]["pixel_accuracy_pooled"], acc
    assert acc["oracle"] > acc["grammar"] and acc["oracle"] > 0.8, acc
    # the oracle's windows, balconies, door and shop moved one by one to the truth itself
    assert acc["oracle_instances"] > acc["oracle"], acc
    # the perspective fit is a quick one to weak likelihoods too (no order is claimed: on real facades
    # with auto-context it does not beat the classifier either, README); a camera or warp gone wrong
    # leaves the model off the labelled facade, every pixel a miss
    assert acc["perspective"] > 0.3 and doc["perspective"]["classifier"]["pixel_accuracy_pooled"] > 0.3, acc
    for v in rows:
        assert set(doc[v]["per_class"]) <= set(A.CLASSES) and 0 <= doc[v]["mean_iou"] <= doc[v]["pixel_accuracy_pooled"]
        assert doc[v]["class_average"] == pytest.approx(np.mean(list(doc[v]["per_class"].values())))
        assert doc[v]["seconds_per_image"] > 0
    # a fit costs more than classifying the photo, and the grammar row pays for both; guided
    # pays for the grammar fit and its own step
    assert doc["guided"]["seconds_per_image"] > doc["grammar"]["seconds_per_image"] > doc["classifier"]["seconds_per_image"]
    # one worker runs the facade's rows one after the other: the wall time covers them all
    assert doc["workers"] == 1
    assert doc["wall_seconds_per_image"] > doc["guided"]["seconds_per_image"] + doc["oracle"]["seconds_per_image"]
    side = read_image(tmp_path / "img" / "facade_50.png")
    assert side.shape[1] > 4 * read_image(FIXTURES / "images" / "facade_50.png").shape[1]
    capsys.readouterr()
    assert main(["bench", "artdeco", "--data", str(tmp_path)]) == 1  # no dataset: a message, not a traceback
    assert f"{tmp_path}: no Art-deco dataset here" in capsys.readouterr().err
    # refused: a file that saw a scored facade, one that does not say, a classifier name it does not know
    from workbench.parse import save_classifier

    save_classifier(clf, tmp_path / "seen.joblib", {"classifier": "autocontext", "facades": [1, 50]})
    save_classifier(clf, tmp_path / "mute.joblib")
    assert main([*bench, "--classifier", str(tmp_path / "seen.joblib")]) == 1
    assert f"{tmp_path / 'seen.joblib'}: trained on facades 50, which this run scores" in capsys.readouterr().err
    assert main([*bench, "--classifier", str(tmp_path / "mute.joblib")]) == 1
    assert f"{tmp_path / 'mute.joblib'}: the file does not say which facades trained it" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main([*bench, "--classifier", "gmm"])
    assert e.value.code == 2 and "gmm: autocontext, forest, or a FILE.joblib" in capsys.readouterr().err


def test_bench_artdeco_cross_validation_folds(tmp_path, capsys):
    # the fixture's facades 1, 2 and 50 lie in folds 0, 1 and 4: each is scored by a classifier
    # trained on the other two; oracle and perspective left out
    from workbench.artdeco_bench import FOLDS, run

    assert sorted(i for f in FOLDS for i in f) == list(range(1, 80))
    assert FOLDS[0][:3] == (1, 6, 11) and FOLDS[4][-1] == 75 and 50 in FOLDS[4]

    tiny = {"method": "robust", "scale": 0.25, "settings": {"sweeps": 0, "restarts": 0, "coarse_scale": 0.5,
            "coarse_evals": 30, "mid_evals": 20, "fine_rounds": 0, "pattern_min": 0.05}}  # a smoke fit
    doc = run(FIXTURES, limit=1, workers=1, classifier="forest", skip=("oracle", "perspective"), cv5=True,
              fit=tiny, log=lambda *a: None)  # fmt: skip
    assert not {"oracle", "oracle_instances", "perspective"} & set(doc)
    assert doc["settings"]["skipped"] == ["oracle", "perspective"] and doc["settings"]["guided"] == "fusion"
    # each fold trains a pixel forest: no held-out posteriors (an auto-context fold trains the learned
    # stage through _train's train_guided, which the stored fixture's `classify --dataset` runs
    # outside the bench; here it took 139 s against 29)
    assert doc["cv5"]["guided_method"] == "fusion"
    cv = doc["cv5"]
    assert [f["facades"] for f in cv["folds"]] == [[1], [2], [50]] and cv["images"] == 3
    for v in ("classifier", "grammar", "instances", "guided"):
        per_fold = [f[v] for f in cv["folds"]]
        assert min(per_fold) <= cv[v]["pixel_accuracy_pooled"] <= max(per_fold)
    # the fold holding facade 50 scores what the fixed split scores: both train on facades 1 and 2
    assert cv["folds"][2]["classifier"] == pytest.approx(doc["classifier"]["pixel_accuracy_pooled"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:  # argparse's usage error
        main(["bench", "artdeco", "--data", str(FIXTURES), "--skip", "grammar"])
    assert e.value.code == 2
    assert "--skip: grammar: only oracle, perspective can be skipped" in capsys.readouterr().err


def test_guided_labels_by_hand():
    from workbench.guided import grammar_prior, guided_labels

    # one pixel, three labels: the classifier prefers 1 (0.5 against 0.3), the fitted map says 2
    post = np.array([0.2, 0.5, 0.3]).reshape(3, 1, 1)
    fitted = np.array([[2]])
    # p_G = 0.9 · onehot + 0.1 / 3: label 1 scores log 0.5 + w log(1/30), label 2 log 0.3 + w log(0.9 + 1/30)
    w_even = np.log(0.5 / 0.3) / np.log((0.9 + 0.1 / 3) / (0.1 / 3))  # where the two tie: w ≈ 0.153
    assert guided_labels(post, fitted, weight=0.0, blur=0.0, floor=0.1)[0, 0] == 1
    assert guided_labels(post, fitted, weight=w_even * 0.95, blur=0.0, floor=0.1)[0, 0] == 1
    assert guided_labels(post, fitted, weight=w_even * 1.05, blur=0.0, floor=0.1)[0, 0] == 2
    # the blur is a fraction of the photo's height: a one-row strip of label 1 in a 100-row map of
    # label 2, blurred by σ = 5 rows, keeps 1/(√(2π)·5) ≈ 0.0798 of its weight at its centre
    lm = np.full((100, 4), 2)
    lm[50] = 1
    prior = grammar_prior(lm, 3, blur=0.05, floor=0.0)
    assert prior[1, 50, 0] == pytest.approx(1 / (np.sqrt(2 * np.pi) * 5), rel=0.01)
    np.testing.assert_allclose(prior.sum(0), 1.0, rtol=1e-5)
    with pytest.raises(ValueError, match=r"likelihoods \(1, 1\) and label map \(100, 4\) differ in size"):
        guided_labels(post, lm)


def test_grammar_features_by_hand():
    from workbench.guided import REACH, grammar_features

    lm = np.zeros((100, 40), int)
    lm[20:30, 10:14] = 1  # a 10 × 4 window in wall
    f = grammar_features(lm, 3)
    assert f.shape[:2] == lm.shape
    d = f[..., :3]  # signed distances to each label's region, in photo heights
    assert d[25, 17, 1] == pytest.approx(0.04)  # 4 columns right of the window's last one
    assert d[25, 11, 1] == pytest.approx(-0.02)  # inside, 2 columns in from the left edge (9 is out)
    assert d[25, 30, 1] == pytest.approx(REACH) and d[0, 0, 1] == pytest.approx(REACH)  # far: clipped
    assert d[25, 11, 0] == pytest.approx(0.02) and d[50, 20, 0] == pytest.approx(-REACH)
    assert (d[..., 2] == REACH).all()  # a label the map lacks is far everywhere
    assert f[25, 11, 3:6].tolist() == [0.0, 1.0, 0.0]  # then the one-hot at the pixel, the context after
    assert (grammar_features(np.ones((30, 20), int), 3)[..., 1] == -REACH).all()  # one label everywhere
    flat = np.array([25 * 40 + 17, 0, 50 * 40 + 20])  # some pixels only: the same rows
    np.testing.assert_array_equal(grammar_features(lm, 3, flat), f.reshape(-1, f.shape[-1])[flat])


def test_the_guided_forest_follows_whichever_input_is_right():
    """Trained where the fitted map is the truth and the posteriors say nothing, it follows the
    map on a new photo; trained the other way round, the posteriors. Either way it must beat the
    input it learned to ignore, by far (2 labels; accuracy balanced over them)."""
    from workbench.guided import GuidedForest

    rng = np.random.default_rng(0)

    def photo(k):
        truth = np.zeros((60, 40), int)
        for _ in range(6):  # rectangles of label 1
            r, c = rng.integers(0, 50), rng.integers(0, 32)
            truth[r:r + rng.integers(4, 10), c:c + rng.integers(3, 8)] = 1
        good = np.stack([truth == 0, truth == 1]).astype(np.float32) * 0.8 + 0.1
        noise = rng.dirichlet([1.0, 1.0], truth.shape).transpose(2, 0, 1).astype(np.float32)
        garbage = rng.integers(0, 2, truth.shape)  # a coin per pixel
        img = rng.integers(0, 255, truth.shape + (3,), dtype=np.uint8)  # pixels say nothing
        return img, truth, good, noise, garbage

    def balanced(pred, truth):  # the mean of the two labels' recalls: 0.5 for a constant answer
        return np.mean([(pred[truth == k] == k).mean() for k in (0, 1)])

    data = [photo(k) for k in range(8)]
    pixel = lambda img: img.astype(np.float32)[..., :1] / 255.0  # noqa: E731
    imgs, truths = [d[0] for d in data], [d[1] for d in data]
    img, truth, good, noise, garbage = photo(99)
    labels = ("background", "window")
    trust_map = GuidedForest(labels, per_class=300, n_estimators=20).fit(
        imgs, truths, [d[3] for d in data], truths, pixel)  # fmt: skip
    acc = balanced(trust_map.predict(pixel(img), noise, truth, stride=1), truth)
    assert acc > 0.95 and balanced(noise.argmax(0), truth) < 0.6, acc
    trust_pixels = GuidedForest(labels, per_class=300, n_estimators=20).fit(
        imgs, truths, [d[2] for d in data], [d[4] for d in data], pixel)  # fmt: skip
    acc = balanced(trust_pixels.predict(pixel(img), good, garbage, stride=1), truth)
    assert acc > 0.95 and balanced(garbage, truth) < 0.6, acc


def test_auto_context_features_are_the_posteriors_around_each_pixel():
    from workbench.autocontext import DIRECTIONS, REACH, context_at, context_features, position_features

    rng = np.random.default_rng(0)
    prob = rng.random((3, 100, 40)).astype(np.float32)
    f = context_features(prob)
    per_reach = 1 + len(DIRECTIONS)  # the box around the pixel, then around each offset
    assert f.shape == (100, 40, 3 * (1 + len(REACH) * per_reach + 2))

    def box(cy, cx, d):  # a direct loop: the d × d box's mean, rows and columns clamped at the border
        rr = np.clip(np.arange(cy - d // 2, cy - d // 2 + d), 0, 99)
        cc = np.clip(np.arange(cx - d // 2, cx - d // 2 + d), 0, 39)
        return np.mean([prob[:, r, c] for r in rr for c in cc], 0)

    y, x = 40, 7
    np.testing.assert_array_equal(f[y, x, :3], prob[:, y, x])
    d = round(REACH[0] * 100)  # the first reach: 2 px at 100 rows (an even box)
    np.testing.assert_allclose(f[y, x, 3:6], box(y, x, d), rtol=1e-5)
    d = round(REACH[1] * 100)  # the second reach: 6 px
    k = 1 + per_reach + 1 + DIRECTIONS.index((1, -1))  # that reach's offset right and up
    np.testing.assert_allclose(f[y, x, 3 * k : 3 * k + 3], box(y - d, x + d, d), rtol=1e-5)
    d = round(REACH[2] * 100)  # the third reach (18 px), to the left: the offset is clamped at column 0
    k = 1 + 2 * per_reach + 1 + DIRECTIONS.index((-1, 0))
    np.testing.assert_allclose(f[y, x, 3 * k : 3 * k + 3], box(y, 0, d), rtol=1e-5)
    np.testing.assert_allclose(f[y, x, -6:-3], prob[:, y, :].mean(1), rtol=1e-6)  # the row's mean
    np.testing.assert_allclose(f[y, x, -3:], prob[:, :, x].mean(1), rtol=1e-6)  # the column's mean
    np.testing.assert_array_equal(context_at(prob, np.array([y * 40 + x])), f[y, x][None])
    pos = position_features((50, 40))
    np.testing.assert_allclose(pos[49, 0], [0.5 / 40, 49.5 / 50])


def test_facade_features_are_edges_their_profiles_and_colour():
    from scipy.ndimage import correlate1d
    from skimage.color import rgb2lab

    from workbench.autocontext import facade_features

    img = np.zeros((40, 30, 3), np.uint8)
    img[10:20, :] = 255  # a white horizontal band: horizontal edges only, on rows 9–10 and 19–20
    f = facade_features(img, sigmas=(1.0,))
    dx, dy = f[..., 0], f[..., 1]
    assert f.shape == (40, 30, 2 + 2 + 2 + 3 + 3)
    assert np.abs(dx).max() < 1e-6 and dy[10, 5] > 0.3 and dy[15, 5] < 1e-3
    # |∂y| against a direct Gaussian-derivative kernel (σ = 1, truncated at 4σ as SciPy does)
    t = np.arange(-4, 5, dtype=float)
    g = np.exp(-(t**2) / 2)
    g /= g.sum()
    col = correlate1d(img.astype(float).mean(-1) / 255, -t * g, axis=0, mode="reflect")
    np.testing.assert_allclose(dy[:, 5], np.abs(col[:, 5]), atol=1e-5)
    np.testing.assert_allclose(f[12, 3, 3], dy[12].mean(), rtol=1e-5)  # |∂y|'s row mean
    np.testing.assert_allclose(f[12, 3, 5], dy[:, 3].mean(), rtol=1e-5)  # |∂y|'s column mean
    lab = rgb2lab(img)
    np.testing.assert_allclose(f[15, 15, 6:9], lab[15, 15] / 100, atol=1e-4)  # inside the band: uniform


def test_auto_context_chain_learns_from_held_out_posteriors(tmp_path):
    # three photos, each its own fold; only photo 2 has label "c". Every held-out posterior of
    # photo 2 comes from forests trained on photos 0 and 1, which never saw "c": its probability
    # there is nil (the temperature's floor), while the chain trained on all three finds "c" on photo 2.
    import joblib

    from workbench.autocontext import AutoContextForest
    from workbench.classify import ForestClassifier
    from workbench.parse import load_classifier

    rng = np.random.default_rng(1)
    imgs, targets = [], []
    for k in range(3):
        img = np.zeros((24, 20, 3), np.uint8)
        img[:12] = 200  # a bright top ("a") over a dark bottom ("b")
        t = np.zeros((24, 20), np.int64)
        t[12:] = 1
        if k == 2:
            img[:12, :, 2] = 0  # photo 2's top is yellow: "c"
            t[:12] = 2
        imgs.append(np.clip(img + rng.integers(0, 30, img.shape), 0, 255).astype(np.uint8))
        targets.append(t)
    labels = ("a", "b", "c")
    clf = AutoContextForest(labels, folds=3, per_class=200, n_estimators=5, stages=3)
    held = clf.fit_held_out(imgs, targets)
    assert len(clf.chain) == 3 and len(held) == 3
    assert held[2][2].max() < 1e-6  # the forests that made photo 2's posteriors never saw "c"
    assert (held[0].argmax(0) == targets[0]).mean() > 0.9  # photo 0 looks like photo 1: right
    final = clf.predict_proba(imgs[2])
    assert (final.argmax(0) == targets[2]).mean() > 0.9
    # the stages before the last classify every 2nd pixel: stage 1 there is the forest's own
    # full-resolution answer, in between interpolated; the last stage sees that context at every pixel
    from workbench.autocontext import context_features

    f1 = clf.chain[0].features(imgs[2])
    p1_full = clf.chain[0].predict_proba(imgs[2], features=f1)
    last, p1 = clf.predict_stages(imgs[2])
    np.testing.assert_allclose(p1[:, ::2, ::2], p1_full[:, ::2, ::2], atol=1e-5)
    assert np.abs(p1[:, 1::2] - p1_full[:, 1::2]).max() > 1e-3  # odd rows: interpolated, not classified
    p2 = clf.chain[1].predict_proba(imgs[2], features=np.concatenate([f1, context_features(p1)], -1), stride=2)
    want = clf.chain[2].predict_proba(imgs[2], features=np.concatenate([f1, context_features(p2)], -1), stride=2)
    np.testing.assert_allclose(last, want, atol=1e-6)  # the last stage at every 2nd pixel too (LAST_STRIDE)
    full_res, _ = clf.predict_stages(imgs[2], stride=1, context_stride=1)
    assert np.abs(full_res - last).max() > 1e-4  # context from every pixel is another answer
    every, _ = clf.predict_stages(imgs[2], stride=1)
    np.testing.assert_allclose(every, clf.chain[2].predict_proba(
        imgs[2], features=np.concatenate([f1, context_features(p2)], -1)), atol=1e-6)  # fmt: skip
    with pytest.raises(ValueError, match="two or more stages, not 1"):
        AutoContextForest(labels, stages=1).fit(imgs, targets)
    # a version-1 file of an auto-context forest (other features) is refused with what to do;
    # a version-1 pixel forest (trained: an untrained one is refused) still loads
    old = tmp_path / "old.joblib"
    joblib.dump({"format": "workbench-classifier", "version": 1, "classifier": clf}, old)
    with pytest.raises(ValueError, match=r"old\.joblib: an auto-context classifier from an older workbench.*"
                                         r"classify --dataset DIR --save old\.joblib"):  # fmt: skip
        load_classifier(old)
    joblib.dump({"format": "workbench-classifier", "version": 1, "classifier": clf.chain[0]}, old)
    assert isinstance(load_classifier(old), ForestClassifier)
    joblib.dump({"format": "workbench-classifier", "version": 1, "classifier": ForestClassifier(labels)}, old)
    with pytest.raises(ValueError, match=r"old\.joblib: .*\(its classifier is not a trained one\)"):
        load_classifier(old)


def test_classifier_saved_and_parse_on_a_photo(stored, tmp_path, capsys):
    # the stored classifier (facades 1 and 2) parses facade 50
    from workbench.parse import load_classifier, read_stored

    clf_path, said = stored
    assert "with the guided stage for artdeco_groups.psml" in said
    clf = load_classifier(clf_path)
    stage = read_stored(clf_path).guided
    assert stage.grammar == "artdeco_groups.psml" and stage.forest.trained_on > 0
    img, lab = A.load_facade(FIXTURES, 2)
    p = clf.predict_proba(img)
    assert p.shape == (len(A.LABELS), *lab.shape) and tuple(clf.labels) == A.LABELS
    acc = (A.to_classes(p.argmax(0)) == lab)[lab < 255].mean()
    assert acc > 0.8, acc  # a facade it was trained on
    out = tmp_path / "parsed"
    photo = FIXTURES / "images" / "facade_50.png"
    assert main(["parse", str(photo), "--grammar", str(ROOT / "grammars" / "artdeco.psml"), "--classifier",
                 str(clf_path), "--quick", "--out", str(out)]) == 0  # fmt: skip
    written = ("labels.png", "guided.png", "instances.png", "overlay.png", "model.glb", "params.properties", "result.json")
    for name in written:
        assert (out / name).is_file(), name
    truth = read_image(FIXTURES / "labels" / "facade_50.png")
    fitted = read_image(out / "labels.png")
    assert fitted.shape[:2] == truth.shape
    # guided.png: the photo's likelihoods (made again here) with the written labels as the prior
    from workbench.guided import guided_labels
    from workbench.likelihood import from_probabilities
    from workbench.parse import photo_likelihoods

    q = from_probabilities(photo_likelihoods(read_image(photo, mode="RGB"), A.LABELS, clf), A.LABELS).prob
    np.testing.assert_array_equal(read_image(out / "guided.png"), guided_labels(q, fitted))
    # instances.png: the written labels' windows, balconies, door and shop moved to those likelihoods
    from workbench.instances import refine_instances

    np.testing.assert_array_equal(read_image(out / "instances.png"), refine_instances(fitted, q, A.LABELS))
    doc = json.loads((out / "result.json").read_text())
    W, H = A.facade_size(truth.shape[1], truth.shape[0])
    assert doc["params"]["facade.width"] == pytest.approx(W) and doc["params"]["facade.height"] == pytest.approx(H)
    # the stored guided stage learned from fits of another grammar than artdeco.psml: the fusion, said so
    assert doc["guided"]["method"] == "fusion" and "learned from fits of artdeco_groups.psml" in doc["guided"]["note"]
    assert "guided.png (fusion)" in capsys.readouterr().out
    # with its own grammar the learned stage makes guided.png: the chain's pixel features and
    # posteriors of the photo (made again here) and the written labels, through the stored stage
    groups = tmp_path / "groups"
    assert main(["parse", str(photo), "--grammar", str(ROOT / "grammars" / "artdeco_groups.psml"), "--classifier",
                 str(clf_path), "--quick", "--out", str(groups)]) == 0  # fmt: skip
    assert "guided.png (learned)" in capsys.readouterr().out
    assert json.loads((groups / "result.json").read_text())["guided"] == {"method": "learned"}
    rgb = read_image(photo, mode="RGB")
    f1 = clf.chain[0].features(rgb)
    want = stage.predict(f1, clf.predict_proba(rgb, features=f1), read_image(groups / "labels.png"))
    guided = read_image(groups / "guided.png")
    np.testing.assert_array_equal(guided, want)
    fusion = guided_labels(from_probabilities(photo_likelihoods(rgb, A.LABELS, clf), A.LABELS).prob,
                           read_image(groups / "labels.png"))  # fmt: skip
    assert (guided != fusion).mean() > 0.01  # not the fusion under another name
    # a grammar edited since the training (one more comment) is another grammar to the stage
    source = A.grammar_for(100, 100, ROOT / "grammars" / "artdeco_groups.psml").source
    assert stage.applies_to(source) and not stage.applies_to(source + "\n// edited\n")
    # with scribbles (which the stage never saw) the fusion, said so: on a third of the photo
    from workbench.classify import scribble_palette
    from workbench.parse import QUICK_FIT, parse

    small = rgb[::3, ::3].copy()
    strokes = np.zeros((*small.shape[:2], 4), np.uint8)
    pal = scribble_palette(A.LABELS)
    strokes[2:6, 2:20] = [*pal[A.LABELS.index("wall")], 255]
    strokes[40:44, 10:30] = [*pal[A.LABELS.index("window")], 255]
    p = parse(small, ROOT / "grammars" / "artdeco_groups.psml", classifier=clf, guided=stage, scribbles=strokes,
              settings=QUICK_FIT)  # fmt: skip
    assert p.guided_method == "fusion" and "knows nothing of scribbles" in p.note
    np.testing.assert_array_equal(p.guided, guided_labels(p.scene.likelihood.prob, p.labels))
    capsys.readouterr()
    (tmp_path / "bad.joblib").write_bytes(b"not a pickle")
    assert main(["parse", str(photo), "--grammar", str(ROOT / "grammars" / "artdeco.psml"), "--classifier",
                 str(tmp_path / "bad.joblib"), "--out", str(out)]) == 1  # fmt: skip
    assert f"{tmp_path / 'bad.joblib'}: not a classifier file" in capsys.readouterr().err
    assert main(["parse", str(photo), "--grammar", str(ROOT / "grammars" / "mug.psml"), "--classifier",
                 str(clf_path), "--out", str(out)]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert "mug.psml" in err and "facade.width" in err
    assert main(["parse", str(photo), "--grammar", str(ROOT / "grammars" / "artdeco.psml"), "--out", str(out)]) == 1
    assert "give --classifier FILE" in capsys.readouterr().err


def test_classify_save_and_dataset_mistakes_are_one_line_each(three_blocks, tmp_path, capsys):
    from PIL import Image

    _, scr = three_blocks
    Image.fromarray(scr, "RGBA").save(tmp_path / "s.png")
    photo = str(DATASETS / "three_blocks" / "input.png")
    cases = [
        (["--scribbles", str(tmp_path / "s.png"), "--scene", str(DATASETS / "three_blocks"), "--save",
          str(tmp_path / "c.pkl")], "a classifier file ends in .joblib"),
        (["--scribbles", str(tmp_path / "s.png"), "--scene", str(DATASETS / "three_blocks")], "give --out DIR"),
        (["--scribbles", str(tmp_path / "s.png"), "--scene", str(DATASETS / "three_blocks"), "--classifier",
          "autocontext", "--out", str(tmp_path / "o")], "autocontext learns from labelled photos"),
    ]  # fmt: skip
    for extra, message in cases:
        assert main(["classify", photo, *extra]) == 1
        assert message in capsys.readouterr().err
    assert main(["classify", "--dataset", str(FIXTURES), "--facades", "1-x", "--save", str(tmp_path / "c.joblib")]) == 1
    assert "--facades '1-x': write ranges" in capsys.readouterr().err
    assert main(["classify", "--dataset", str(tmp_path), "--save", str(tmp_path / "c.joblib")]) == 1
    assert "no facade_N.png photos with labels" in capsys.readouterr().err
    assert main(["classify", photo, "--dataset", str(FIXTURES), "--save", str(tmp_path / "c.joblib")]) == 1
    assert "give no photo" in capsys.readouterr().err
    assert main(["classify", photo, "--scribbles", str(tmp_path / "s.png"), "--scene", str(DATASETS / "three_blocks"),
                 "--no-guided", "--out", str(tmp_path / "o")]) == 1  # fmt: skip
    assert "--no-guided, --quick and --workers go with --dataset" in capsys.readouterr().err
    assert main(["classify", "--dataset", str(FIXTURES), "--classifier", "forest", "--grammar", "g.psml", "--save",
                 str(tmp_path / "c.joblib")]) == 1  # fmt: skip
    assert "they go with an autocontext classifier" in capsys.readouterr().err
    assert main(["classify", "--dataset", str(FIXTURES), "--grammar", str(tmp_path / "none.psml"), "--save",
                 str(tmp_path / "c.joblib")]) == 1  # fmt: skip
    assert "none.psml" in capsys.readouterr().err  # before the chain's training, not after
    assert main(["classify", "--dataset", str(FIXTURES), "--workers", "0", "--save", str(tmp_path / "c.joblib")]) == 1
    assert "--workers 0: give 1 to 256 processes" in capsys.readouterr().err
    # facades asked for by number must all be there (a typo would train on fewer photos unsaid)
    assert main(["classify", "--dataset", str(FIXTURES), "--facades", "1-3", "--save", str(tmp_path / "c.joblib")]) == 1
    assert f"--facades 1-3: no photo with labels for facade 3 in {FIXTURES}" in capsys.readouterr().err
    # held-out facades may train a file, and it is said (here before a mistake stops it)
    assert main(["classify", "--dataset", str(FIXTURES), "--facades", "2,50", "--workers", "0", "--save",
                 str(tmp_path / "c.joblib")]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert "note: --facades takes in held-out test facades (50); `bench artdeco` refuses this file" in err, err
    assert "--workers 0" in err
    assert main(["classify", photo, "--scribbles", str(tmp_path / "s.png"), "--scene", str(DATASETS / "three_blocks"),
                 "--facades", "1-2", "--out", str(tmp_path / "o")]) == 1  # fmt: skip
    assert "--facades, --grammar, --no-guided, --quick and --workers go with --dataset" in capsys.readouterr().err
    assert not (tmp_path / "c.joblib").exists() and not (tmp_path / "c.pkl").exists()
