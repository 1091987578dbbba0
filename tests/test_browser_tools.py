"""The workbench as a daily tool, in a real headless Chromium on a real viser server: scene
switching, looking through the camera, painting scribbles, fix toggles, the θ history, the
energy plot, uploads and downloads."""

import re
import threading
import time

import numpy as np
import pytest
from conftest import DATASETS, free_port, wait_for
from test_browser import ENERGY, energy_of

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def wb(tmp_path_factory):
    from workbench.viewer import serve

    root = tmp_path_factory.mktemp("root")
    wb = serve(DATASETS / "three_blocks", port=free_port(), block=False, root=root)
    wb.panels._method.value = "gd"  # these tests step the paper's descent (the page's default is robust)
    yield wb
    wb.close()


@pytest.fixture()
def page(browser, wb):
    wb.open_scene("three_blocks")  # each test starts from the scene as shipped
    page = browser.new_page(viewport={"width": 1400, "height": 900}, accept_downloads=True)
    page.goto(f"http://127.0.0.1:{wb.server.get_port()}")
    page.get_by_text(ENERGY).first.wait_for(timeout=60_000)
    wait_for(lambda: wb.server.get_clients(), timeout=20)
    yield page
    page.close()


def client_of(wb):
    return list(wb.server.get_clients().values())[-1]


def canvas_point(page, cam, xy):
    """Where image pixel ``xy`` is on the canvas when the browser looks through ``cam``: the
    vertical field of view is the camera's, the canvas's aspect stretches the horizontal."""
    bb = page.locator("canvas").first.bounding_box()
    fx = (xy[0] - cam.width / 2) / (bb["width"] / bb["height"] * cam.height) + 0.5
    fy = xy[1] / cam.height
    return bb["x"] + fx * bb["width"], bb["y"] + fy * bb["height"]


def looks_along(c, cam) -> float:
    d = np.asarray(c.look_at) - np.asarray(c.position)
    return float(d @ -cam.pose[:3, 2] / np.linalg.norm(d))


def click_steps(page, wb, n: int) -> None:
    """Press Step ``n`` times, each once the one before has landed in the history."""
    page.get_by_role("tab", name="Fit").click()
    scrubber = page.get_by_role("slider").last  # the history's (the Fit tab's only slider)
    for _ in range(n):
        k = len(wb.history)
        page.get_by_role("button", name="Step").click()
        wait_for(lambda k=k: len(wb.history) > k + (k == 0), timeout=30)  # the first adds the start too
        # and in the page: the plot's data goes out before the scrubber's range
        wait_for(lambda: scrubber.get_attribute("aria-valuemax") == str(len(wb.history) - 1))


def look_through(page, wb):
    """Press the button; wait until the browser itself reports the scene camera's eye, direction
    and up. The server's copy of the camera changes the moment it is set, and the page reports
    in-between states (the new fov with the old pose) while it animates, so only a report from
    the page that has all of it counts."""
    client, cam = client_of(wb), wb.scene.camera
    landed = threading.Event()

    def check(c):
        if (np.allclose(c.position, cam.eye, atol=1e-3) and looks_along(c, cam) > 1 - 1e-6
                and np.allclose(c.up_direction, cam.pose[:3, 1], atol=1e-6)):  # fmt: skip
            landed.set()

    client.camera.on_update(check)  # viser has no way to detach it; it ends with the page
    page.get_by_role("button", name="Look through camera").click()
    assert landed.wait(20), "the browser never reported the scene camera"
    settled(wb)


def settled(wb, quiet: float = 0.6, at=None) -> None:
    """Wait until the browser's camera reports stop changing (viser animates camera moves), and,
    given ``at``, until its eye is there: a busy page may be quiet for a while before its first
    report of the camera the server gave it (CI saw its built-in default, (3, 3, 3), then)."""
    def still():
        a = np.asarray(client_of(wb).camera.position).copy()
        if at is not None and not np.allclose(a, at, atol=1e-3):
            return False
        time.sleep(quiet)
        return np.array_equal(a, client_of(wb).camera.position)

    wait_for(still, timeout=20)


def test_opening_facade_after_three_blocks_leaves_none_of_its_nodes(page, wb):
    old = {f"/model/{lab}" for lab in wb.scene.labels[1:]}
    assert old <= set(wb.server.scene._handle_from_node_name)  # drawn now
    page.get_by_role("tab", name="Scene").click()
    serial = wb.state.serial
    wb.panels._scene.value = "facade"
    page.get_by_role("button", name="Open scene").click()
    wait_for(lambda: wb.state.serial > serial and wb.renders_done and wb.model is not None)
    wait_for(lambda: {f"/model/{lab}" for lab in wb.scene.labels[1:]} <= set(wb.server.scene._handle_from_node_name))
    nodes = set(wb.server.scene._handle_from_node_name)
    assert not old & nodes, old & nodes
    # the open tab stays the Scene tab (the page is not rebuilt)
    assert page.get_by_role("tab", name="Scene").get_attribute("aria-selected") == "true"
    # a scene with windows: the page now offers the instances view too
    page.get_by_label("view", exact=True).click()
    page.get_by_role("option", name="instances", exact=True).wait_for(timeout=10_000)
    page.keyboard.press("Escape")


def test_look_through_camera_puts_the_photo_behind_the_model(page, wb):
    from workbench.camera import Camera

    look_through(page, wb)
    c = client_of(wb).camera
    cam: Camera = wb.scene.camera
    assert c.fov == pytest.approx(cam.yfov, abs=1e-6)
    fwd = -cam.pose[:3, 2]
    np.testing.assert_allclose(c.up_direction, cam.pose[:3, 1], atol=1e-6)
    # the photo plane lies beyond every corner of the model, so no face pokes through it
    lo, hi = wb.model.bounds()
    corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(3, -1).T
    assert ((corners - cam.eye) @ fwd).max() < wb.photo_depth


def test_a_click_ray_is_the_screen_ray_of_the_browser_camera(page, wb):
    from workbench.viewer.paint import screen_ray

    got = []
    wb.server.scene.on_click(modifier="shift")(got.append)  # beside the brush's own
    settled(wb, at=wb.server.initial_camera.position)
    page.keyboard.down("Shift")
    page.mouse.click(300, 500)
    page.keyboard.up("Shift")
    ev = wait_for(lambda: got and got[0])
    c = ev.client.camera
    o, d = screen_ray(c.position, c.wxyz, c.fov, c.aspect, ev.screen_pos)
    np.testing.assert_allclose(o, ev.ray_origin, atol=1e-4)
    np.testing.assert_allclose(d, np.asarray(ev.ray_direction) / np.linalg.norm(ev.ray_direction), atol=1e-3)


def test_painting_strokes_retrains_the_likelihoods_and_the_energy(page, wb):
    look_through(page, wb)
    page.get_by_role("tab", name="Paint").click()
    cam, truth = wb.scene.camera, wb.scene.truth_labels
    old_prob, old_energy = wb.scene.likelihood.prob.copy(), energy_of(page)
    ys, xs = np.nonzero(truth == wb.scene.labels.index("north"))
    dot = (xs[len(xs) // 2] + 0.5, ys[len(ys) // 2] + 0.5)
    wb.panels._paint_label.value = "north"
    wait_for(lambda: wb.panels.brush_settings()[0] == wb.scene.labels.index("north"))
    x, y = canvas_point(page, cam, dot)
    page.keyboard.down("Shift")
    page.mouse.click(x, y)
    page.keyboard.up("Shift")
    (t,) = wait_for(lambda: (s := wb.brush.targets()) is not None and (s,))
    py, px = np.nonzero(t == wb.scene.labels.index("north"))
    assert abs(px.mean() - dot[0]) < 1.5 and abs(py.mean() - dot[1]) < 1.5  # painted where clicked
    assert "paint a second label" in wait_for(lambda: wb.panels._paint_msg.content)
    # Shift+drag a box over the ground (background in the truth) as the second label
    wb.panels._paint_label.value = "background"
    wait_for(lambda: wb.panels.brush_settings()[0] == 0)
    a, b = canvas_point(page, cam, (20, 400)), canvas_point(page, cam, (140, 460))
    page.keyboard.down("Shift")
    page.mouse.move(*a)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(a[0] + (b[0] - a[0]) * k / 10, a[1] + (b[1] - a[1]) * k / 10)
    page.mouse.up()
    page.keyboard.up("Shift")
    try:
        msg = wait_for(lambda: "Likelihoods from a **forest**" in wb.panels._paint_msg.content
                       and wb.panels._paint_msg.content, timeout=30)  # fmt: skip
    except AssertionError:
        raise AssertionError(f"no likelihoods: {wb.panels._paint_msg.content!r}") from None
    t = wb.brush.targets()
    by, bx = np.nonzero(t == 0)
    assert abs(bx.min() - 20) <= 2 and abs(bx.max() - 139) <= 2 and abs(by.min() - 400) <= 2 and abs(by.max() - 459) <= 2
    assert (truth[t == 0] == 0).all()
    new = wb.scene.likelihood.prob
    assert np.abs(new - old_prob).max() > 0.1  # a likelihood changed
    assert wait_for(lambda: energy_of(page) != old_energy, timeout=20)  # and the energy shown
    assert "ms after the stroke" in msg
    # Undo drops the box: only the dot is left
    page.get_by_role("button", name="Undo stroke").click()
    wait_for(lambda: (s := wb.brush.targets()) is not None and not (s == 0).any())


def test_a_fixed_parameter_does_not_move_during_run(page, wb):
    page.get_by_role("tab", name="Parameters").click()
    name = wb.objective.params.names[0]
    page.get_by_text("fixed during Step / Run").click()
    page.get_by_text(f"fix {name}", exact=True).click()
    wait_for(lambda: wb.panels.fixed() == {name})
    theta0 = wb.theta.copy()
    page.get_by_role("tab", name="Fit").click()
    wb.panels._settings["max iterations"].value = 15
    page.get_by_role("button", name="Run").click()
    wait_for(lambda: wb.last_fit is not None and not wb.fit_thread.is_alive(), timeout=90)  # its status last
    theta = wb.last_fit.theta
    assert theta[0] == theta0[0]  # exactly where the slider put it
    assert np.abs(theta[1:] - theta0[1:]).max() > 1e-3  # while the others moved
    assert "converged" in wb.panels._status.content or "limit reached" in wb.panels._status.content


def test_the_history_jumps_back_to_an_earlier_theta_with_its_energy(page, wb):
    click_steps(page, wb, 3)
    assert len(wb.history) == 4  # the start and three steps
    entry = wb.history[1]
    slider = page.get_by_role("slider").last  # the history scrubber (the Fit tab's only slider)
    wait_for(lambda: slider.get_attribute("aria-valuemax") == "3" and slider.get_attribute("aria-valuenow") == "3")
    slider.focus()
    slider.press("Home")
    slider.press("ArrowRight")
    try:
        wait_for(lambda: np.array_equal(wb.theta, entry.theta))
    except AssertionError:
        raise AssertionError(f"no jump: {wb.panels._status.content!r}, history {wb.panels._history.value}") from None
    wait_for(lambda: abs(energy_of(page) - entry.energy) <= 0.05 + 1e-9 * abs(entry.energy))  # shown to 0.1
    assert wb.last_energy == pytest.approx(entry.energy, rel=1e-6)
    assert "history entry 1" in wb.panels._status.content
    # its marks name its ends; after Reset there is no entry, and no "1" (the range a slider needs)
    ends = page.locator(".mantine-Slider-markLabel:visible")
    assert ends.all_inner_texts() == ["0", "3"]
    page.get_by_role("button", name="Reset").click()
    wait_for(lambda: ends.all_inner_texts() == ["none"])


def test_the_plot_shows_iteration_numbers_on_its_x_axis(page, wb):
    click_steps(page, wb, 2)
    plot = page.locator(".u-over").first
    plot.wait_for(timeout=10_000)
    plot.scroll_into_view_if_needed()
    bb = plot.bounding_box()
    page.mouse.move(bb["x"] + bb["width"] - 2, bb["y"] + bb["height"] / 2)  # the cursor on the last point
    value = page.locator(".u-legend .u-series").first.locator(".u-value")
    text = wait_for(lambda: (v := value.inner_text().strip()) and v != "--" and v, timeout=10)
    assert re.fullmatch(r"\d+", text), text  # an iteration number, not a date
    assert int(text) == len(wb.history) - 1


def test_arrow_keys_move_a_slider_by_a_hundredth_and_not_the_camera(page, wb):
    page.get_by_role("tab", name="Parameters").click()
    settled(wb, at=wb.server.initial_camera.position)  # the page's first reports may be stale
    cam_before = np.asarray(client_of(wb).camera.position).copy()
    p = wb.objective.params.params[0]
    before = wb.theta[0]
    slider = page.get_by_role("slider").first
    slider.focus()
    slider.press("ArrowLeft")
    wait_for(lambda: wb.theta[0] != before)
    assert before - wb.theta[0] == pytest.approx((p.max - p.min) / 100, rel=0.5)
    time.sleep(1.0)
    np.testing.assert_allclose(client_of(wb).camera.position, cam_before, atol=1e-6)


def _upload(page, tab, button, path):
    page.get_by_role("tab", name=tab).click()
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name=re.compile(button)).click()
    chooser.value.set_files(str(path))


def test_uploads_of_an_image_a_likelihood_a_properties_file_and_a_bad_one(page, wb, tmp_path):
    from PIL import Image

    h, w = wb.scene.image.shape[:2]
    photo = np.zeros((h, w, 3), np.uint8)
    photo[:, :, 1] = np.arange(w, dtype=np.uint8)[None] % 251
    Image.fromarray(photo).save(tmp_path / "photo.png")
    _upload(page, "Scene", "Upload input image", tmp_path / "photo.png")
    wait_for(lambda: np.array_equal(wb.scene.image, photo))
    layer = np.full((h, w), 64, np.uint8)
    Image.fromarray(layer).save(tmp_path / "north.png")
    _upload(page, "Scene", "Upload likelihood", tmp_path / "north.png")
    k = wb.scene.labels.index("north")
    wait_for(lambda: abs(float(np.median(wb.scene.likelihood.prob[k])) - 64 / 255) < 0.01)
    Image.fromarray(layer[: h // 2]).save(tmp_path / "south.png")  # half the camera's height
    _upload(page, "Scene", "Upload likelihood", tmp_path / "south.png")
    msg = wait_for(lambda: wb.panels._scene_msg.content.startswith("**Refused**") and wb.panels._scene_msg.content)
    assert msg == f"**Refused**: `south.png`: image is {w}×{h // 2}; the scene's camera is {w}×{h}"
    name = wb.objective.params.names[1]
    (tmp_path / "theta.properties").write_text(f"{name} = {wb.objective.params.params[1].min}\n")
    _upload(page, "Parameters", "Load parameters", tmp_path / "theta.properties")
    wait_for(lambda: wb.theta[1] == wb.objective.params.params[1].min)
    (tmp_path / "bad.properties").write_text("no.such.parameter = 1\n")
    _upload(page, "Parameters", "Load parameters", tmp_path / "bad.properties")
    msg = wait_for(lambda: "no.such.parameter" in wb.panels._param_msg.content and wb.panels._param_msg.content)
    assert msg.startswith("**Refused**") and "does not have" in msg


def test_downloads_reach_the_browser(page, wb):
    import io
    import zipfile

    page.get_by_role("tab", name="Fit").click()
    with page.expect_download(timeout=30_000) as dl:
        page.get_by_role("button", name="Download parameters").click()
    from pathlib import Path

    from workbench.psml import parse_properties

    props = parse_properties(Path(dl.value.path()).read_text())
    for name, v in wb.objective.params.as_dict(wb.theta).items():
        assert props.number(name) == pytest.approx(v, rel=1e-9)
    with page.expect_download(timeout=60_000) as dl:
        page.get_by_role("button", name="Download results (.zip)").click()
    names = zipfile.ZipFile(io.BytesIO(Path(dl.value.path()).read_bytes())).namelist()
    assert {"result/params.properties", "result/result.json", "result/labels.png", "result/model.glb"} <= set(names)
