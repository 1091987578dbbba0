"""Estimating the view θv with θg (``fit --fit-view``) on a scene whose camera is wrong."""

import json
import math
import re
import shutil
import sys

import numpy as np
import pytest
from conftest import DATASETS, GRAMMARS

from workbench.camera import camera_from_dict
from workbench.cli import main
from workbench.fit import objective_for
from workbench.scene import load_scene
from workbench.synth import camera_toml
from workbench.view import VIEW_NAMES, OrbitView, view_error

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@pytest.fixture(scope="module")
def blocks():
    scene = load_scene(DATASETS / "three_blocks")
    return scene, OrbitView.around(scene.camera, scene.grammar.derive(scene.parameters.as_dict()))


def test_orbit_view_starts_at_the_scene_camera_and_round_trips_as_a_table(blocks):
    scene, view = blocks
    cam = view.camera(view.parameters.values)
    np.testing.assert_allclose(cam.pose, scene.camera.pose, atol=1e-12)
    assert cam.fy == pytest.approx(scene.camera.fy)
    theta_v = np.array([5.0, -3.0, 1.1, 40.0])
    moved = view.camera(theta_v)
    # the rig orbits the pivot: still looking at it, at 1.1× the distance, with a 40° field of view
    to_pivot = view.pivot - moved.eye
    assert np.degrees(np.arccos(to_pivot @ -moved.pose[:3, 2] / np.linalg.norm(to_pivot))) < 1e-6
    assert np.linalg.norm(to_pivot) == pytest.approx(1.1 * np.linalg.norm(view.pivot - scene.camera.eye))
    assert math.degrees(moved.yfov) == pytest.approx(40.0)
    again = camera_from_dict(view.table(theta_v))
    np.testing.assert_allclose(again.pose, moved.pose, atol=1e-9)
    assert view_error(again, moved)["axis_deg"] < 1e-6
    # the objective's θ is (θg, θv); at the scene's view it gives the scene's energy
    obj = objective_for(scene, fit_view=True)
    assert obj.params.names[obj.n_model :] == VIEW_NAMES
    # by default only the orbit is free: distance and yfov trade against the model's scale
    assert obj.params.free[obj.n_model :].tolist() == [True, True, False, False]
    theta_g = scene.parameters.values
    assert obj.energy(obj.params.values) == pytest.approx(objective_for(scene).energy(theta_g))
    with pytest.raises(ValueError, match="unknown view parameter"):
        objective_for(scene, fit_view=["roll"])


def test_fit_view_recovers_a_wrong_camera(tmp_path, blocks, capsys):
    scene, view = blocks
    fov = math.degrees(scene.camera.yfov)
    wrong = view.table([3.0, -2.0, 1.0, fov])  # the camera the scene file claims: 3.6° off
    src, scene_dir, out = DATASETS / "three_blocks", tmp_path / "scene", tmp_path / "fit"
    shutil.copytree(src, scene_dir)
    text = (src / "scene.toml").read_text().replace('"../../grammars/', f'"{GRAMMARS.as_posix()}/')
    text = re.sub(r"\[camera\].*?(?=\[likelihoods\])", camera_toml(wrong) + "\n", text, flags=re.S)
    (scene_dir / "scene.toml").write_text(text)
    before = view_error(camera_from_dict(wrong), scene.camera)["axis_deg"]

    assert main(["fit", str(scene_dir), "--fit-view", "yaw,pitch", "--method", "cmaes", "--quiet",
                 "--out", str(out)]) == 0  # fmt: skip
    fitted = camera_from_dict(tomllib.loads((out / "camera.toml").read_text())["camera"])
    after = view_error(fitted, scene.camera)
    assert before > 3.0 and after["axis_deg"] < 0.5, after
    doc = json.loads((out / "result.json").read_text())
    assert set(doc["view"]["params"]) == set(VIEW_NAMES)
    assert doc["view"]["params"]["view.yfov"] == pytest.approx(fov)  # not asked for: kept
    assert doc["truth"]["max_error_pct"] < 2.0 and set(doc["params"]) == set(scene.parameters.names)

    assert main(["fit", str(scene_dir), "--fit-view", "roll", "--out", str(tmp_path / "x")]) == 1
    assert "--fit-view: unknown view parameter(s) roll" in capsys.readouterr().err
