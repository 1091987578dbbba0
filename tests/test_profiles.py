"""The facade grammar's start from the likelihoods' profiles (workbench/profiles.py)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from workbench import artdeco as A
from workbench.fit import objective_for
from workbench.likelihood import from_probabilities
from workbench.parse import QUICK_FIT, fit_facade
from workbench.profiles import best_start, profile_starts, roof_line, window_columns
from workbench.psml import ParameterSet
from workbench.scene import Scene

GROUPS = A.GROUPS
W_PX, H_PX = 240, 400  # a small photo: 6 × 10 units
# a facade with none of the defaults' layout: eight bays (default 3), seven storeys (default 5)
# and no continuous balconies, the attic a storey like the others
TRUTH = {"bays": 8, "margin.left": 0.5, "margin.right": 0.2, "window.fill": 0.55, "ground.height": 1.4,
         "floor.height": 1.05, "floors": 7, "window.sill": 0.25, "window.height": 0.6, "band.lower": 0,
         "band.upper": 0, "attic.height": 1.05, "attic.window.height": 0.6, "roof.height": 0.6}  # fmt: skip


def _scene(values: dict | None = None, grammar=A.PLAIN) -> tuple[Scene, np.ndarray]:
    """The facade rendered at ``values`` (OSMesa), as a scene whose likelihoods are that render's
    (the oracle's 0.9 on the rendered label); returns the scene and the rendered label map."""
    g = A.grammar_for(W_PX, H_PX, grammar)
    cam = A.frontal_camera(W_PX, H_PX)
    flat = A.likelihood_from(np.full((len(A.LABELS), H_PX, W_PX), 1 / len(A.LABELS), np.float32))
    scene = Scene(Path("synthetic"), g, cam, np.zeros((H_PX, W_PX, 3), np.uint8), flat, 0.0)
    obj = objective_for(scene)
    rendered = obj.label_map(obj.params.with_values(values or TRUTH).values)
    lik = A.likelihood_from(A.oracle_probabilities(A.to_classes(rendered)))
    return Scene(Path("synthetic"), g, cam, scene.image, lik, 0.0), rendered


def test_profiles_read_bays_and_storeys_off_a_rendered_facade():
    scene, rendered = _scene()
    guess = profile_starts(scene.parameters, scene.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert guess["bays"] == 8 and guess["floors"] == 7
    px = 10 / H_PX  # a pixel, in units; the grid's step is about 1/47 of each range
    for k, step in (("margin.left", 1.5 / 47), ("margin.right", 1.5 / 47), ("window.fill", 0.75 / 47),
                    ("floor.height", 1.4 / 27), ("window.height", 1.0 / 27)):  # fmt: skip
        assert abs(guess[k] - TRUTH[k]) <= step + 2 * px, (k, guess[k], TRUTH[k])
    # windows show where the first one starts, not how ground and sill share that height
    first = guess["ground.height"] + guess["window.sill"]
    assert abs(first - (TRUTH["ground.height"] + TRUTH["window.sill"])) <= 2.6 / 27 + 2 * px, first
    # the window columns the layout implies are the rendered ones, read by a direct loop
    window = A.LABELS.index("window")
    truth_cols = np.array([(rendered[:, x] == window).any() for x in range(W_PX)])
    got = window_columns(guess, A.facade_size(W_PX, H_PX)[0], W_PX)
    assert (got != truth_cols).sum() <= 2 * 8  # a pixel at each window's edges, at most


def test_profiles_leave_a_grammar_without_the_names_alone():
    scene, _ = _scene()
    ps = scene.parameters
    size = A.facade_size(W_PX, H_PX)
    # the same names with bays fixed (a user's `bays.fixed = true`): no column layout to search
    fixed = ParameterSet(tuple(replace(p, fixed=p.fixed or p.name == "bays") for p in ps.params))
    assert profile_starts(fixed, scene.likelihood, size) == []
    # likelihoods without a window label: nothing to read
    other = from_probabilities(np.full((3, H_PX, W_PX), 1 / 3, np.float32), ("background", "wall", "sky"))
    assert profile_starts(ps, other, size) == []
    # a grammar with none of the names (the one-sky-slab grammar of the bench test)
    slab = ParameterSet(tuple(replace(p, name="slab." + p.name) for p in ps.params))
    assert profile_starts(slab, scene.likelihood, size) == []


def test_the_facade_fit_starts_at_the_profiles_and_keeps_their_layout():
    scene, rendered = _scene()
    start = best_start(objective_for(scene).scaled(QUICK_FIT["scale"]), scene.likelihood,
                       A.facade_size(W_PX, H_PX))  # fmt: skip
    # the energy took a profile layout over the defaults (3 bays, 5 floors): the photo's counts
    chosen = scene.parameters.as_dict(start)
    assert (chosen["bays"], chosen["floors"]) == (8, 7)
    full, res = fit_facade(scene, {**QUICK_FIT, "start": "profiles"})
    np.testing.assert_allclose(res.history[0].theta, start, atol=1e-9)
    got = full.params.as_dict(res.theta)
    assert round(got["bays"]) == 8 and round(got["floors"]) == 7
    agree = (full.label_map(res.theta) == rendered).mean()
    assert agree > 0.9, agree


def test_the_energy_keeps_the_defaults_when_they_explain_the_photo_best():
    # rendered at the defaults themselves, no grid layout of the profiles can beat them
    scene, _ = _scene(A.grammar_for(W_PX, H_PX, A.PLAIN).parameters.as_dict())
    obj = objective_for(scene).scaled(0.5)
    starts = profile_starts(obj.params, scene.likelihood, A.facade_size(W_PX, H_PX))
    assert len(starts) == 16 and len({(s["bays"], s["floors"]) for s in starts}) == 16
    np.testing.assert_array_equal(best_start(obj, scene.likelihood, A.facade_size(W_PX, H_PX)), obj.params.values)


def test_profiles_read_two_kinds_of_bay_off_the_groups_grammar():
    # one wide bay at each end (1.3 units, windows 0.6 of it) around four narrow ones (fill 0.4)
    truth = {**TRUTH, "bays": 4, "side.bays": 1, "side.bay": 1.3, "side.window.fill": 0.6, "window.fill": 0.4}
    scene, rendered = _scene(truth, GROUPS)
    guess = profile_starts(scene.parameters, scene.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert (guess["side.bays"], guess["bays"], guess["floors"]) == (1, 4, 7)
    for k, step in (("margin.left", 1.5 / 23), ("margin.right", 1.5 / 23), ("side.bay", 2.2 / 23),
                    ("side.window.fill", 0.75 / 23), ("window.fill", 0.75 / 23)):  # fmt: skip
        assert abs(guess[k] - truth[k]) <= step + 2 * 10 / H_PX, (k, guess[k], truth[k])
    window = A.LABELS.index("window")
    truth_cols = np.array([(rendered[:, x] == window).any() for x in range(W_PX)])
    got = window_columns(guess, A.facade_size(W_PX, H_PX)[0], W_PX)
    assert (got != truth_cols).sum() <= 2 * 6
    # the plain grammar has no side bays to propose
    plain, _ = _scene()
    assert all("side.bays" not in g for g in profile_starts(plain.parameters, plain.likelihood,
                                                            A.facade_size(W_PX, H_PX)))  # fmt: skip


def test_the_roof_line_is_where_roof_and_sky_begin():
    # rows, top to bottom: 30 of sky, 50 of roof with dormer windows in half its columns, 320 of wall
    # with windows: the line lies 320 rows (8 units) up, and without roof or sky it is the top
    lab = np.full((H_PX, W_PX), A.CLASSES.index("wall"), np.uint8)
    lab[:30] = A.CLASSES.index("sky")
    lab[30:80] = A.CLASSES.index("roof")
    lab[40:60, ::2] = A.CLASSES.index("window")
    lab[100:300:20, 10:200] = A.CLASSES.index("window")
    lik = A.likelihood_from(A.oracle_probabilities(lab))
    assert roof_line(lik, 10.0) == 8.0
    flat = from_probabilities(np.full((3, H_PX, W_PX), 1 / 3, np.float32), ("background", "wall", "window"))
    assert roof_line(flat, 10.0) == 10.0


def test_with_the_storeys_fixed_the_profiles_propose_columns_alone():
    scene, _ = _scene()
    ps = scene.parameters
    fixed = ParameterSet(tuple(replace(p, fixed=p.fixed or p.name == "floors") for p in ps.params))
    starts = profile_starts(fixed, scene.likelihood, A.facade_size(W_PX, H_PX))
    assert starts and all(set(g) == {"bays", "margin.left", "margin.right", "window.fill"} for g in starts)
    assert starts[0]["bays"] == 8


def test_profiles_read_balconies_taller_than_the_default_sill():
    # balconies 0.35 high and 0.8 of the bay wide under windows on a 0.4 sill (defaults: 0.2, 0.65,
    # 0.3): the windows show only ground + sill, so the sill must grow to hold the balcony
    truth = {**TRUTH, "ground.height": 1.25, "window.sill": 0.4, "balcony.height": 0.35, "balcony.fill": 0.8}
    scene, rendered = _scene(truth)
    guess = profile_starts(scene.parameters, scene.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert (guess["bays"], guess["floors"]) == (8, 7)
    px = 10 / H_PX
    assert abs(guess["balcony.height"] - 0.35) <= 0.6 / 39 + 2 * px, guess["balcony.height"]
    assert abs(guess["balcony.fill"] - 0.8) <= 0.8 / 39 + 2 / 28, guess["balcony.fill"]  # a bay is 28 px
    assert guess["window.sill"] >= guess["balcony.height"]
    # the balcony rows under the first window column, by a direct loop over the render, against
    # the rows the guess puts its balconies in (each storey's window foot less the balcony height)
    window, balcony = A.LABELS.index("window"), A.LABELS.index("balcony")
    x = next(x for x in range(W_PX) if (rendered[:, x] == window).any())
    seen = np.array([rendered[y, x] == balcony for y in range(H_PX)])
    y = 10 - (np.arange(H_PX) + 0.5) * px
    foot = guess["ground.height"] + guess["window.sill"] + guess["floor.height"] * np.arange(7)
    said = ((y[:, None] > foot - guess["balcony.height"]) & (y[:, None] < foot)).any(1)
    assert seen.sum() >= 7 * 12 and (seen != said).sum() <= 7 * 3, ((seen != said).sum(), seen.sum())


def test_profiles_read_the_continuous_balconies():
    # the second storey from the bottom and the attic carry a balcony across the bays, 0.3 high;
    # the other storeys' balconies are 0.5 of their bay wide (defaults: the first storey and the
    # attic, 0.25)
    truth = {**TRUTH, "ground.height": 1.25, "window.sill": 0.4, "balcony.height": 0.3, "balcony.fill": 0.5,
             "band.lower": 2, "band.upper": 1, "band.height": 0.3, "band.window.height": 0.6}  # fmt: skip
    scene, rendered = _scene(truth)
    guess = profile_starts(scene.parameters, scene.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert (guess["bays"], guess["floors"], guess["band.lower"], guess["band.upper"]) == (8, 7, 2, 1)
    assert abs(guess["band.height"] - 0.3) <= 0.55 / 39 + 2 * 10 / H_PX, guess["band.height"]
    # the render has those bands, by a direct loop: the storeys (bottom up) whose balcony row spans the bays
    balcony = A.LABELS.index("balcony")
    y = 10 - (np.arange(H_PX) + 0.5) * 10 / H_PX
    wide = [y[r] for r in range(H_PX) if (rendered[r, 40:200] == balcony).mean() > 0.9]
    assert sorted({int((v - 1.25) // 1.05) + 1 for v in wide}) == [2, 7]
    # bands 0.45 high on a 0.45 sill over single balconies of 0.1: the windows show only ground +
    # sill, and the sill the rows and the single balconies propose is shorter than the band, so it
    # grows to hold it (until 2026-12-20 the band was held to that sill: 0.12 here), the windows
    # staying where they are
    tall, _ = _scene({**truth, "ground.height": 1.2, "window.sill": 0.45, "balcony.height": 0.1, "band.height": 0.45})
    guess = profile_starts(tall.parameters, tall.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert (guess["band.lower"], guess["band.upper"]) == (2, 1)
    assert abs(guess["band.height"] - 0.45) <= 0.55 / 39 + 2 * 10 / H_PX, guess["band.height"]
    assert guess["window.sill"] >= guess["band.height"]
    assert abs(guess["ground.height"] + guess["window.sill"] - 1.65) <= 2 * 10 / H_PX
    # balconies under the windows only: no band proposed
    plain, _ = _scene({**truth, "band.lower": 0, "band.upper": 0})
    guess = profile_starts(plain.parameters, plain.likelihood, A.facade_size(W_PX, H_PX))[0]
    assert (guess["band.lower"], guess["band.upper"]) == (0, 0)


def test_the_lattice_fit_first_takes_the_groups_grammars_path(monkeypatch):
    # the lattice grammar with its offsets held at 0 is the groups grammar box for box, and its
    # parameters come in the same order: its first stage is the groups grammar's fit, step for step
    truth = {**TRUTH, "bays": 4, "side.bays": 1, "side.bay": 1.3, "side.window.fill": 0.6, "window.fill": 0.4}
    groups, _ = _scene(truth, GROUPS)
    full_g, res_g = fit_facade(groups, QUICK_FIT)  # no offsets: one stage
    lattice = replace(groups, grammar=A.grammar_for(W_PX, H_PX, A.LATTICE))
    full_l, res_l = fit_facade(lattice, QUICK_FIT)
    first = res_l.history[: len(res_g.history)]
    for a, b in zip(res_g.history, first):
        got = full_l.params.as_dict(b.theta)
        assert {k: got[k] for k in full_g.params.names} == full_g.params.as_dict(a.theta)
        assert all(v == 0 for k, v in got.items() if k not in full_g.params.names)
        assert (a.index, a.energy, a.evaluations) == (b.index, b.energy, b.evaluations)
    # the second stage goes on from there, its iterations numbered after the first's, never higher
    second = res_l.history[len(res_g.history):]
    assert second and [h.index for h in second] == list(range(res_g.iterations + 1, res_g.iterations + 1 + len(second)))
    assert res_l.energy <= res_g.energy and min(h.energy for h in second) <= res_g.history[-1].energy
    # without FIT's "lattice" settings there is no second stage: every parameter is searched at once
    import workbench.parse as P

    monkeypatch.setattr(P, "fit_offsets", lambda *a, **k: pytest.fail("a second stage without its settings"))
    _, once = fit_facade(lattice, {k: v for k, v in QUICK_FIT.items() if k != "lattice"})
    np.testing.assert_array_equal(once.history[0].theta, res_l.history[0].theta)
    assert once.evaluations != res_g.evaluations  # the offsets were searched too


def test_the_lattice_stage_moves_storeys_and_columns_where_the_render_has_them():
    from workbench.parse import FIT, LATTICE_OFFSETS, fit_offsets

    # four bays of 1.3 and five storeys of 1.3; the second storey's windows 0.25 higher, the
    # third's 0.25 shorter, the fourth without balconies (0.2 high elsewhere), the second column's
    # windows 0.6 and the fourth's −0.6 of their wall to the side (0.23 units; 40 pixels a unit)
    regular = {**TRUTH, "bays": 4, "floors": 5, "floor.height": 1.3, "attic.height": 1.3, "window.height": 0.7,
               "window.fill": 0.4, "balcony.height": 0.2, "band.lower": 0, "band.upper": 0}  # fmt: skip
    offsets = {"row2.dy": 0.25, "row3.dh": -0.25, "row4.db": -0.2, "col2.dx": 0.6, "col4.dx": -0.6}
    scene, rendered = _scene({**regular, **offsets}, A.LATTICE)
    full = objective_for(scene)
    ps = full.params
    start = ps.with_values(regular).values  # the regular layout, every offset 0
    names = [n for n in ps.names if LATTICE_OFFSETS.fullmatch(n)]
    res = fit_offsets(scene, full.scaled(FIT["scale"]), start, names, FIT)
    got = ps.as_dict(res.theta)
    for k in ("row2.dy", "row3.dh"):  # the compass search's last step is 5·10⁻³ of a range (0.004)
        assert abs(got[k] - offsets[k]) <= 0.02, (k, got[k])
    assert max(0.0, 0.2 + got["row4.db"]) <= 0.02, got["row4.db"]  # any db ≤ −0.2 leaves none
    for k in ("col2.dx", "col4.dx"):  # 0.1 of dx is 0.04 units: a pixel and a half, ¾ of one as searched
        assert abs(got[k] - offsets[k]) <= 0.12, (k, got[k])
    # nothing else moved: every other parameter held, no other offset by more than that
    held = ps.as_dict(start)
    assert all(np.isclose(got[k], held[k], rtol=0, atol=1e-9) for k in ps.names if k not in names)
    others = {k: got[k] for k in names if k not in offsets and abs(got[k]) > 0.03}
    assert not others, others
    was, now = (full.label_map(start) == rendered).mean(), (full.label_map(res.theta) == rendered).mean()
    assert now > 0.99 and now > was + 0.05, (was, now)
