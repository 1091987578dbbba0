"""The facade grammars (artdeco.psml, artdeco_groups.psml, artdeco_lattice.psml) and fitting any facade
grammar in the benchmark."""

import numpy as np
import pytest
from conftest import ROOT

from workbench import artdeco as A
from workbench.cli import main

FIXTURES = ROOT / "tests" / "fixtures" / "artdeco"
GROUPS = ROOT / "grammars" / "artdeco_groups.psml"
LATTICE = ROOT / "grammars" / "artdeco_lattice.psml"


def _boxes(model, label=None) -> np.ndarray:
    """Every (label, origin, size) of a model's terminals, sorted: a model as a set of boxes."""
    names = sorted({t.label for t in model.terminals})
    rows = [(names.index(t.label), *t.origin, *t.size) for t in model.terminals if label in (None, t.label)]
    return np.array(sorted(rows))


def test_groups_grammar_without_side_bays_is_artdeco_box_for_box():
    plain, groups = A.grammar_for(309, 641, A.PLAIN), A.grammar_for(309, 641, GROUPS)
    ps = plain.parameters
    rng = np.random.default_rng(3)
    for _ in range(20):
        values = ps.as_dict(ps.lower + rng.random(len(ps.names)) * (ps.upper - ps.lower))
        extra = {"side.bays": rng.uniform(0, 0.49), "side.bay": rng.uniform(0.3, 2.5),
                 "side.window.fill": rng.uniform(0.15, 0.9)}  # fmt: skip
        a, b = _boxes(plain.derive(values)), _boxes(groups.derive({**values, **extra}))
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_groups_grammar_places_the_side_bays_by_hand():
    # a 309 × 641 photo is W = 4.8206 units wide; 0.3 margins leave a bay band of W − 0.6. One side
    # bay of 1.2 at each end, its window half of it, centred; two centre bays share the rest, their
    # windows 0.4 of a bay. No continuous balconies, so every storey's windows stand 0.3 above it
    g = A.grammar_for(309, 641, GROUPS)
    W = 10 * 309 / 641
    values = {"side.bays": 1, "side.bay": 1.2, "side.window.fill": 0.5, "bays": 2, "window.fill": 0.4,
              "margin.left": 0.3, "margin.right": 0.3, "band.lower": 0, "band.upper": 0}  # fmt: skip

    def columns(v, y):  # the windows' x extents whose bottom is at y
        w = _boxes(g.derive({**values, **v}), "window")
        return w[np.isclose(w[:, 2], y)][:, [1, 4]] @ np.array([[1, 1], [0, 1]])  # (x0, x0 + sx)

    c = (W - 0.6 - 2.4) / 2
    want = [(0.6, 1.2), *((1.5 + j * c + 0.3 * c, 1.5 + j * c + 0.7 * c) for j in range(2)),
            (W - 1.5 + 0.3, W - 1.5 + 0.9)]  # fmt: skip
    for storey in range(4):  # the ground floor is 1.6, a storey 1.1 (the fifth is the attic)
        np.testing.assert_allclose(columns({}, 1.6 + 1.1 * storey + 0.3), want, atol=1e-12)
    # the dormers (0.2 above the roof band, which starts at 1.6 + 4 · 1.1 + 1.1) stand in the same
    # columns, and so do the windows of a storey with a continuous balcony (0.05 of wall, the
    # 0.25 balcony, then its windows)
    np.testing.assert_allclose(columns({}, 7.1 + 0.2), want, atol=1e-12)
    np.testing.assert_allclose(columns({"band.lower": 1}, 1.6 + 0.05 + 0.25), want, atol=1e-12)
    # side groups wider than 40 % of the band are held there: two bays of 0.4 (W − 0.6) / 2 a side
    s = 0.4 * (W - 0.6) / 2
    got = columns({"side.bays": 2, "side.bay": 2.5}, 1.6 + 0.3)
    c = (W - 0.6 - 4 * s) / 2
    left = [(0.3 + k * s + 0.25 * s, 0.3 + k * s + 0.75 * s) for k in range(2)]
    centre = [(0.3 + 2 * s + j * c + 0.3 * c, 0.3 + 2 * s + j * c + 0.7 * c) for j in range(2)]
    right = [(x0 + 2 * s + 2 * c, x1 + 2 * s + 2 * c) for x0, x1 in left]
    np.testing.assert_allclose(got, left + centre + right, atol=1e-12)


def test_lattice_grammar_at_zero_offsets_is_the_groups_grammar_box_for_box():
    groups, lattice = A.grammar_for(309, 641, GROUPS), A.grammar_for(309, 641, LATTICE)
    ps = groups.parameters
    assert set(ps.names) < set(lattice.parameters.names)
    rng = np.random.default_rng(4)
    for _ in range(20):
        values = ps.as_dict(ps.lower + rng.random(len(ps.names)) * (ps.upper - ps.lower))
        a, b = _boxes(groups.derive(values)), _boxes(lattice.derive(values))  # the offsets at 0
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_lattice_offsets_move_their_own_storey_and_column_by_hand():
    # three bays of (W − 0.6) / 3 between 0.3 margins, windows 0.4 of a bay; five storeys of 1.1
    # over a 1.6 ground floor, windows 0.6 high on a 0.3 sill, the fifth the attic (its windows 0.6
    # too); no continuous balconies, no side bays
    g = A.grammar_for(309, 641, LATTICE)
    W = 10 * 309 / 641
    bw = (W - 0.6) / 3
    values = {"bays": 3, "window.fill": 0.4, "margin.left": 0.3, "margin.right": 0.3, "band.lower": 0,
              "band.upper": 0, "side.bays": 0, "attic.window.height": 0.6}  # fmt: skip
    moved = {**values, "row2.dy": 0.1, "row2.dh": 0.05, "row5.dy": -0.1, "col2.dx": 0.5, "col3.dx": -1.0}
    windows = _boxes(g.derive(moved), "window")
    got = sorted((round(b[2], 9), round(b[1], 9), round(b[1] + b[4], 9), round(b[2] + b[5], 9)) for b in windows
                 if b[2] < 7.1)  # (y0, x0, x1, y1) of every storey's windows, the dormers left out
    want = []
    for storey in range(5):
        dy, dh = {1: (0.1, 0.05), 4: (-0.1, 0.0)}.get(storey, (0.0, 0.0))
        y0 = 1.6 + 1.1 * storey + 0.3 + dy
        for col, dx in enumerate((0.0, 0.5, -1.0)):  # the wall beside a window shares 0.6 of the bay
            x0 = 0.3 + col * bw + 0.6 * bw * (1 + dx) / 2
            want.append((y0, x0, x0 + 0.4 * bw, y0 + 0.6 + dh))
    np.testing.assert_allclose(got, sorted(want), atol=1e-9)
    # the balconies (0.65 of a bay) hang from the moved sill, moved as their windows are: by the
    # same fraction of the wall beside them
    balconies = _boxes(g.derive(moved), "balcony")
    second = balconies[np.isclose(balconies[:, 2] + balconies[:, 5], 1.6 + 1.1 + 0.3 + 0.1)]
    x0 = [0.3 + col * bw + 0.35 * bw * (1 + dx) / 2 for col, dx in enumerate((0.0, 0.5, -1.0))]
    np.testing.assert_allclose(np.sort(second[:, 1]), x0, atol=1e-9)
    np.testing.assert_allclose(second[:, 4], 0.65 * bw, atol=1e-9)


def test_the_lattice_fit_searches_only_the_offsets_the_layout_has():
    from workbench.parse import LATTICE_OFFSETS as NAMES
    from workbench.parse import _moving

    g = A.grammar_for(309, 641, LATTICE)
    ps = g.parameters
    offsets = [n for n in ps.names if NAMES.fullmatch(n)]
    assert len(offsets) == 8 * 4 + 12
    # (floors, bays, side bays, the storey with a continuous balcony, from the bottom; 0 none)
    for floors, bays, sides, band in ((5, 3, 0, 0), (7, 4, 1, 2), (2, 10, 1, 0)):
        # balconies of the whole bay: a wider one is clamped there, so only a narrower one shows rowK.bf
        theta = ps.with_values({"floors": floors, "bays": bays, "side.bays": sides, "side.bay": 0.4,
                                "band.lower": band, "band.upper": 0, "balcony.fill": 1.0}).values  # fmt: skip
        rows = range(1, floors + 1)
        want = ([f"row{k}.{d}" for k in rows for d in ("dy", "dh")]
                + [f"row{k}.{d}" for k in rows if k != band for d in ("db", "bf")]  # a band: no balconies of its own
                + [f"col{k}.dx" for k in range(1, min(12, bays + 2 * sides) + 1)])  # fmt: skip
        assert sorted(_moving(g, theta, offsets)) == sorted(want), (floors, bays, sides, band)


def test_a_set_holds_the_parameters_it_is_told_and_names_one_it_lacks():
    ps = A.grammar_for(309, 641, LATTICE).parameters
    held = ps.holding(["row1.dy", "col3.dx"])
    assert [p.name for p in held.params if p.fixed] == [p.name for p in ps.params if p.fixed or p.name in
                                                        ("row1.dy", "col3.dx")]  # fmt: skip
    assert not ps["row1.dy"].fixed  # a copy: the grammar's own set is unchanged
    with pytest.raises(KeyError, match=r"unknown parameter\(s\) to fix: row9\.dy"):
        ps.holding(["row1.dy", "row9.dy"])


def test_a_stored_search_without_the_lattice_stage_is_the_same_search_for_a_grammar_without_offsets():
    from workbench.parse import FIT, fit_search

    before = {k: v for k, v in FIT.items() if k != "lattice"}  # FIT as a file of 2026-12-21 stored it
    groups, lattice = (A.grammar_for(309, 641, g).parameters.names for g in (GROUPS, LATTICE))
    assert fit_search(before, groups) == fit_search(FIT, groups)
    assert fit_search(before, lattice) != fit_search(FIT, lattice)


def test_bench_fits_the_grammar_it_is_given(tmp_path, capsys):
    # a facade grammar of one sky-labelled slab (its frame fixed: nothing to fit): the grammar row
    # then scores exactly the share of sky in the truth, whatever the classifier says
    from workbench.artdeco_bench import run

    (tmp_path / "sky.psml").write_text("""grammar Sky {
        method Facade() { rules { parent::i("box", {@facade.width, @facade.height, 0.01}){sky}; sky::{j3d.terminal}; } }
        method main() { rules { Axiom::I("box", {1, 1, 1}){m}; m::useattributes("sky.properties", ""){facade()}; } }
    }""")  # fmt: skip
    (tmp_path / "sky.properties").write_text("facade.width = 5\nfacade.height = 10\n"
                                             "facade.width.fixed = true\nfacade.height.fixed = true\n")  # fmt: skip
    tiny = {"method": "robust", "scale": 0.25, "settings": {"sweeps": 0, "coarse_evals": 10, "mid_evals": 10,
            "fine_rounds": 0, "pattern_min": 0.05}}  # fmt: skip
    doc = run(FIXTURES, limit=1, workers=1, classifier="forest", skip=("perspective",), fit=tiny,
              grammar=tmp_path / "sky.psml", log=lambda *a: None)  # fmt: skip
    _, truth = A.load_facade(FIXTURES, 50)
    sky = (truth == A.CLASSES.index("sky")).sum() / (truth < len(A.CLASSES)).sum()
    assert doc["grammar"]["pixel_accuracy_pooled"] == pytest.approx(sky, abs=1e-12)
    assert doc["oracle"]["pixel_accuracy_pooled"] == pytest.approx(sky, abs=1e-12)  # fitted to the truth: the same slab
    assert doc["settings"]["grammar"] == str(tmp_path / "sky.psml")
    # a grammar the photo's frame cannot be set through, or one that makes a label the facades
    # do not have, is refused before any training
    capsys.readouterr()
    assert main(["bench", "artdeco", "--data", str(FIXTURES), "--grammar", str(ROOT / "grammars" / "mug.psml")]) == 1
    err = capsys.readouterr().err
    assert "mug.psml" in err and "no facade.width or facade.height parameter" in err and "Traceback" not in err
    (tmp_path / "chimney.psml").write_text((tmp_path / "sky.psml").read_text().replace("sky", "chimney"))
    (tmp_path / "chimney.properties").write_text((tmp_path / "sky.properties").read_text())
    assert main(["bench", "artdeco", "--data", str(FIXTURES), "--grammar", str(tmp_path / "chimney.psml")]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path / 'chimney.psml'}: the grammar makes labels the likelihoods do not know: chimney" in err
