"""The browser workbench on a real viser server, driven by a real headless Chromium."""

import re
import time

import pytest
from conftest import DATASETS, free_port, scribbles_from, wait_for

pytestmark = pytest.mark.browser
ENERGY = re.compile(r"Energy ([\d.]+)")


@pytest.fixture(scope="module")
def workbench():
    from workbench.viewer import serve

    wb = serve(DATASETS / "three_blocks", port=free_port(), block=False)
    yield wb
    wb.close()


def open_page(browser, wb):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(f"http://127.0.0.1:{wb.server.get_port()}")
    page.get_by_text(ENERGY).first.wait_for(timeout=60_000)
    return page


def energy_of(page) -> float:
    return float(ENERGY.search(page.get_by_text(ENERGY).first.inner_text()).group(1))


def pick_method(page, wb, name: str) -> None:
    """Choose the Fit tab's method in the page, as a user does (the default is robust)."""
    page.get_by_role("tab", name="Fit").click()
    page.get_by_label("method", exact=True).click()
    page.get_by_role("option", name=name, exact=True).click()
    wait_for(lambda: wb.panels._method.value == name)


def wait_change(fn, old, timeout=20.0):
    end = time.time() + timeout
    while time.time() < end:
        new = fn()
        if new != old:
            return new
        time.sleep(0.2)
    return fn()


def test_page_has_a_slider_per_parameter_and_energy(browser, workbench):
    page = open_page(browser, workbench)
    assert page.locator("[role=slider]").count() == len(workbench.objective.params)
    assert energy_of(page) == pytest.approx(workbench.last_energy, rel=1e-3)
    assert workbench.server.get_host() == "127.0.0.1"
    page.close()


def test_moving_a_slider_changes_energy_and_overlay(browser, workbench):
    page = open_page(browser, workbench)
    before = energy_of(page)
    img = page.locator("img:not([src^='data:image/svg']):not([src^='data:image/gif'])").first  # the overlay
    src_before = img.get_attribute("src")
    slider = page.locator("[role=slider]").first
    slider.focus()
    slider.press("End")
    after = wait_change(lambda: energy_of(page), before)
    assert after != before
    assert wait_change(lambda: img.get_attribute("src"), src_before) != src_before
    assert workbench.theta[0] == pytest.approx(workbench.objective.params.upper[0])
    slider.press("Home")
    wait_change(lambda: energy_of(page), after)
    page.close()


def test_two_tabs_see_the_same_slider_values(browser, workbench):
    workbench.reset()
    a, b = open_page(browser, workbench), open_page(browser, workbench)
    top = workbench.objective.params.upper[1]
    assert workbench.theta[1] < top  # the press below must move it
    slider = a.locator("[role=slider]").nth(1)
    slider.focus()
    slider.press("End")
    wait_for(lambda: workbench.theta[1] == pytest.approx(top))
    other = b.locator("[role=slider]").nth(1)
    assert float(wait_for(lambda: (v := other.get_attribute("aria-valuenow")) and abs(float(v) - top) < 1e-6 and v)) \
        == pytest.approx(top)  # fmt: skip
    a.close()
    b.close()


def test_step_lowers_the_energy(browser, workbench):
    n = workbench.renders_done
    workbench.reset()
    wait_for(lambda: workbench.renders_done > n and workbench._renderer.idle.is_set())
    page = open_page(browser, workbench)
    e0 = workbench.last_energy
    wait_for(lambda: abs(energy_of(page) - e0) <= 0.05 + 1e-9 * abs(e0))  # θ0's energy, shown to 0.1
    before = energy_of(page)
    pick_method(page, workbench, "gd")  # a descent step
    page.get_by_role("button", name="Step").click()
    after = wait_change(lambda: energy_of(page), before, timeout=30)
    assert after < before
    page.close()


def test_broken_grammar_shows_error_and_keeps_model(browser, workbench):
    page = open_page(browser, workbench)
    n_terminals = len(workbench.model.terminals)
    page.get_by_role("tab", name="Grammar").click()
    box = page.locator("textarea").first
    assert "monospace" in box.evaluate("e => getComputedStyle(e).fontFamily")
    assert box.bounding_box()["height"] > 300  # a tall editor, not a 104 px box
    # as wide as the panel (the Apply button's width), its label above it: beside it, the label
    # took a third of the row and lines were cut after 25 characters (a new user's find)
    assert box.bounding_box()["width"] >= 0.95 * page.get_by_role("button", name="Apply").bounding_box()["width"]
    box.fill('grammar Broken {\n  method main() { rules { Axiom::i("box" {a}; } }\n}\n')
    box.blur()
    time.sleep(0.5)
    page.get_by_role("button", name="Apply").click()
    err = page.get_by_text(re.compile(r"building_mass\.psml:2:\d+:")).first
    err.wait_for(timeout=20_000)
    assert "last good model is kept" in page.content()
    assert len(workbench.model.terminals) == n_terminals
    page.close()


def test_uploaded_scribbles_retrain_the_likelihoods(browser, workbench, tmp_path):
    from PIL import Image

    scene = workbench.scene
    path = tmp_path / "scribbles.png"
    Image.fromarray(scribbles_from(scene.truth_labels, scene.labels), "RGBA").save(path)
    old = scene.likelihood
    page = open_page(browser, workbench)
    page.get_by_role("tab", name="Scene").click()
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name=re.compile("Upload scribbles")).click()
    chooser.value.set_files(str(path))
    page.get_by_text(re.compile(r"Likelihoods from forest")).first.wait_for(timeout=90_000)
    new = workbench.scene.likelihood
    assert new is not old and new.labels == old.labels
    # the forest's likelihoods agree with the truth on most pixels
    assert (new.prob.argmax(0) == scene.truth_labels).mean() > 0.9
    page.close()


def test_a_browser_fit_gives_the_clis_theta_every_time(browser, workbench, tmp_path):
    import json

    from workbench.cli import main

    assert main(["fit", str(DATASETS / "three_blocks"), "--method", "gd", "--max-iter", "12", "--quiet",
                 "--out", str(tmp_path / "cli")]) == 0  # fmt: skip
    cli = json.loads((tmp_path / "cli" / "result.json").read_text())["params"]
    page = open_page(browser, workbench)
    page.get_by_role("tab", name="Scene").click()  # the scene as on disk (other tests uploaded)
    serial = workbench.state.serial
    page.get_by_role("button", name="Open scene").click()
    wait_for(lambda: workbench.state.serial > serial)
    pick_method(page, workbench, "gd")  # its settings show once it is chosen
    box = page.get_by_label("max iterations", exact=True)
    box.fill("12")
    box.press("Enter")
    wait_for(lambda: workbench.panels.fit_settings()[1]["max_iter"] == 12)
    got = []
    for _ in range(2):
        workbench.panels._status.content = ""
        page.get_by_role("button", name="Reset").click()
        wait_for(lambda: workbench.panels._status.content == "reset to θ0")
        assert not workbench.history and (workbench.theta == workbench.theta0).all()
        workbench.fitter.last = None
        page.get_by_role("button", name="Run").click()
        wait_for(lambda: workbench.last_fit is not None, timeout=60)
        got.append(workbench.objective.params.as_dict(workbench.last_fit.theta))
        # while the fit ran, the render worker drew every step: it must not have disturbed it
        assert workbench.renders_done > 0
    assert got[0] == got[1] == cli  # exactly, not approximately
    page.close()


def test_the_cost_view_shows_its_colour_scale(browser, workbench):
    page = open_page(browser, workbench)
    assert not page.get_by_text("cost, nats per pixel").is_visible()
    page.get_by_label("view", exact=True).click()
    page.get_by_role("option", name="cost", exact=True).click()
    wait_for(lambda: workbench.view_mode == "cost")
    page.get_by_text("cost, nats per pixel").wait_for(timeout=10_000)
    page.close()


def test_the_guided_view_is_offered_and_instances_only_where_a_scene_has_windows(browser, workbench):
    import numpy as np

    from workbench.viewer.drawing import view_image

    page = open_page(browser, workbench)
    page.get_by_label("view", exact=True).click()
    guided = page.get_by_role("option", name="guided", exact=True)
    guided.wait_for(timeout=10_000)  # the options are shown: now their absence means something
    assert page.get_by_role("option", name="instances", exact=True).count() == 0  # three_blocks: no window
    guided.click()
    wait_for(lambda: workbench.view_mode == "guided")
    st = workbench.state
    want = view_image(st.shown, st.shown_objective.energy_fn, workbench.label_map, "guided")
    assert not np.array_equal(want, view_image(st.shown, st.shown_objective.energy_fn, workbench.label_map, "labels"))
    wait_for(lambda: np.array_equal(workbench.current_view, want))
    page.close()
