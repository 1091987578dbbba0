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


def test_bench_artdeco_cli_on_a_fixture_facade(tmp_path, capsys):
    out = tmp_path / "doc.json"
    rc = main(["bench", "artdeco", "--data", str(FIXTURES), "--limit", "1", "--workers", "1", "--quick",
               "--out", str(tmp_path / "img"), "--json", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["images"] == 1 and doc["split"] == "test" and doc["settings"]["quick"]
    acc = {v: doc[v]["pixel_accuracy_pooled"] for v in ("classifier", "grammar", "oracle", "perspective")}
    # the grammar prior helps the forest; fitted to the truth itself it does better still
    assert acc["oracle"] > acc["grammar"] > acc["classifier"], acc
    assert acc["perspective"] > doc["perspective"]["classifier"]["pixel_accuracy_pooled"], acc
    assert acc["oracle"] > 0.8, acc
    for v in ("classifier", "grammar", "oracle", "perspective"):
        assert set(doc[v]["per_class"]) <= set(A.CLASSES) and 0 <= doc[v]["mean_iou"] <= doc[v]["pixel_accuracy_pooled"]
    side = read_image(tmp_path / "img" / "facade_50.png")
    assert side.shape[1] > 4 * read_image(FIXTURES / "images" / "facade_50.png").shape[1]
    capsys.readouterr()
    assert main(["bench", "artdeco", "--data", str(tmp_path)]) == 1  # no dataset: a message, not a traceback
    assert f"{tmp_path}: no Art-deco dataset here" in capsys.readouterr().err
