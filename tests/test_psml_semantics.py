"""Derivation semantics: Algorithm 1 by hand and each operation of PSML.md §6."""

import numpy as np
import pytest
from conftest import GRAMMARS
from psml_util import derive

from workbench import load_grammar
from workbench.geometry import model_triangles, terminal_triangles


def by_label(model):
    out = {}
    for t in model.terminals:
        out.setdefault(t.label, []).append(t)
    return out


def test_algorithm1_terminals_by_hand():
    g = load_grammar(GRAMMARS / "building_mass.psml")
    m = g.derive()
    vis = by_label(m)
    assert set(m.labels) == {"south", "north", "east"}
    # width 10, height 6, depth 8; westwidth 4; west.northdepth 3; south 2.5; north 5
    (north,), (south,), (east,) = vis["north"], vis["south"], vis["east"]
    np.testing.assert_allclose(north.origin, [0, 0, 0])
    np.testing.assert_allclose(north.size, [4, 5, 3])
    np.testing.assert_allclose(south.origin, [0, 0, 3])
    np.testing.assert_allclose(south.size, [4, 2.5, 5])
    np.testing.assert_allclose(east.origin, [4, 0, 0])
    np.testing.assert_allclose(east.size, [6, 6, 8])
    spaces = [t for t in m.terminals if t.void]
    assert len(spaces) == 2 and all(t.label == "space" for t in spaces)
    np.testing.assert_allclose(sorted(t.size[1] for t in spaces), [1.0, 3.5])
    assert g.parameters.names == (
        "building.width", "building.height", "building.depth", "building.westwidth",
        "building.west.northdepth", "building.west.northheight", "building.west.southheight",
    )  # fmt: skip


def test_algorithm1_parameters_move_geometry():
    g = load_grammar(GRAMMARS / "building_mass.psml")
    m = g.derive({"building.westwidth": 5.0, "building.width": 12.0})
    east = by_label(m)["east"][0]
    np.testing.assert_allclose(east.origin, [5, 0, 0])
    np.testing.assert_allclose(east.size, [7, 6, 8])


def test_split_absolute_rel_flt_and_clipping():
    m = derive('Axiom::i("box", {10, 1, 1}) split("x", {2, rel(0.3), flt(1), flt(3)}){a, b, c, d};')
    sizes = {t.label: t.size[0] for t in m.terminals}
    assert sizes["a"] == pytest.approx(2) and sizes["b"] == pytest.approx(3)
    assert sizes["c"] == pytest.approx(1.25) and sizes["d"] == pytest.approx(3.75)
    m = derive('Axiom::i("box", {5, 1, 1}) split("x", {2, 2, 2, 2}){a, b, c, d};')
    got = [(t.label, t.origin[0], t.size[0]) for t in m.terminals]
    assert got == [("a", 0, 2), ("b", 2, 2), ("c", 4, pytest.approx(1))]  # d dropped, c clipped
    m = derive('Axiom::i("box", {5, 1, 1}) split("x", {0, 5}){a, b};')
    assert [t.label for t in m.terminals] == ["b"]  # a piece of size 0 yields no shape


def test_repeat_rounds_tile_count():
    m = derive('Axiom::i("box", {10, 1, 1}) repeat("x", 3){a};')
    assert len(m.terminals) == 3
    np.testing.assert_allclose([t.size[0] for t in m.terminals], [10 / 3] * 3)
    m = derive('Axiom::i("box", {1, 1, 1}) repeat("x", 5){a};')
    assert len(m.terminals) == 1


def test_comp_faces_and_fewer_names():
    m = derive('Axiom::i("box", {4, 3, 2}) comp("faces", 0.5){f, b, l, r, top, bot};')
    t = {x.label: x for x in m.terminals}
    np.testing.assert_allclose(t["f"].origin, [0, 0, 1.5])
    np.testing.assert_allclose(t["f"].size, [4, 3, 0.5])
    np.testing.assert_allclose(t["r"].origin, [3.5, 0, 0])
    np.testing.assert_allclose(t["top"].origin, [0, 2.5, 0])
    m = derive('Axiom::i("box", {4, 3, 2}) comp("faces", 0.5){f, b};')
    assert [x.label for x in m.terminals] == ["f", "b"]


def test_comp_makes_no_slab_thinner_than_a_split_piece(tmp_path):
    """A face slab 1e-308 thick on a 10-unit box: its scale (size / thickness) was ∞ and its
    primitive bounds NaN, with numpy's overflow warnings; now no slab, as a split makes no piece
    that thin (1e-12), in one derivation and in a batch. 1e-11 still gives all six, finite."""
    import warnings

    from psml_util import program

    from workbench.psml import Grammar

    for th, want in (("1 / 1e308", []), ("1e-13", []), ("1e-11", ["f", "b", "l", "r", "top", "bot"])):
        g = Grammar(program(f'Axiom::i("box", {{10, 10, 10}}) comp("faces", {th}){{f, b, l, r, top, bot}};'), "t.psml")
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            for m in (g.derive(), *g.derive_many([{}, {}])):
                assert [x.label for x in m.terminals] == want, th
                for x in m.terminals:
                    fields = ("size", "prim_lo", "prim_hi", "clip_lo", "clip_hi")
                    assert all(np.isfinite(getattr(x, f)).all() for f in fields)
                    assert sorted(x.size)[0] == pytest.approx(1e-11)  # the slab's thickness


def test_rotation_right_hand_rule_and_translation_along_rotated_axes():
    # r("y", 90): x axis turns to -z (counter-clockwise seen from +y)
    m = derive('Axiom::i("box", {2, 1, 2}) r("y", 90) t(1, 0, 0){a};')
    (a,) = m.terminals
    np.testing.assert_allclose(a.axes[0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(a.axes[2], [1, 0, 0], atol=1e-12)
    # rotation about the centre (1, 0.5, 1) keeps it; t(1,0,0) then moves along -z
    centre = a.origin + (a.size / 2) @ a.axes
    np.testing.assert_allclose(centre, [1, 0.5, 0], atol=1e-12)
    m = derive('Axiom::i("box", {1, 1, 1}) r("z", 90){a};')
    np.testing.assert_allclose(m.terminals[0].axes[0], [0, 1, 0], atol=1e-12)


def test_scale_void_label_color():
    m = derive('Axiom::s(2, 3, 4) color(1, 0, 0){a, b}; a::label("wall"){j3d.terminal}; '
               'b::void(){j3d.terminal};')  # fmt: skip
    a, b = m.terminals
    assert a.label == "wall" and a.color == (1.0, 0.0, 0.0)
    np.testing.assert_allclose(a.size, [2, 3, 4])
    assert b.void and m.labels == ("wall",)


def test_clipped_cylinder_is_a_piece_of_a_cylinder():
    m = derive('Axiom::i("cylinder", {2, 2, 2}) split("x", {1, 1}){a, b};')
    a, b = m.terminals
    ta, tb = terminal_triangles(a).reshape(-1, 3), terminal_triangles(b).reshape(-1, 3)
    assert ta[:, 0].max() == pytest.approx(1) and tb[:, 0].min() == pytest.approx(1)
    assert ta[:, 2].min() == pytest.approx(0, abs=1e-6) and ta[:, 2].max() == pytest.approx(2)


def test_methods_arguments_locals_fields_if_for_conditions():
    extra = """double base = 2;
    method Part(double k) {
        double w = base * k;
        double acc = 0;
        for (int i = 0; i < 3; i++) { acc = acc + 1; }
        if (acc == 3) { rules { parent : w > 3 : s(w, acc, 1){big}; parent::{small}; } }
        else { rules { parent::{wrong}; } }
    }"""
    m = derive("Axiom::{part(1), part(2)};", extra=extra)
    assert [t.label for t in m.terminals] == ["small", "big"]
    np.testing.assert_allclose(m.terminals[1].size, [4, 3, 1])


def test_at_parameters_bind_lexically_and_math(tmp_path):
    props = "p.w = 4\np.h: 9\np.d 2\n"
    extra = """method Box() {
        rules {
            parent::i("box", {@w, Math.sqrt(@h), Math.max(d, 1)}){x};
            x::s(w, scope.sy, @d){j3d.terminal};
        }
    }"""
    m = derive('Axiom::useattributes("p.properties", "p"){box()};', tmp_path, props, extra=extra)
    np.testing.assert_allclose(m.terminals[0].size, [4, 3, 2])
    m = derive('Axiom::useattributes("p.properties", "p"){box()};', tmp_path, props,
               values={"p.w": 6}, extra=extra)  # fmt: skip
    np.testing.assert_allclose(m.terminals[0].size, [6, 3, 2])


@pytest.mark.parametrize("name", ["building_mass", "facade", "house", "silo", "mug"])
def test_every_shipped_grammar_derives(name):
    g = load_grammar(GRAMMARS / f"{name}.psml")
    m = g.derive()
    assert m.visible and len(g.parameters) >= 4
    tris, ids = model_triangles(m)
    assert tris.shape[1:] == (3, 3) and len(ids) == len(tris) and np.isfinite(tris).all()


def test_facade_counts_follow_parameters():
    g = load_grammar(GRAMMARS / "facade.psml")
    m = g.derive()
    windows = [t for t in m.terminals if t.label == "window"]
    # floor(16 / 3.2) = 5 floors; floor((14 - 1.4) / 2.6) = 4 columns
    assert len(windows) == 20
    np.testing.assert_allclose(windows[0].size[:2], [1.2, 1.8])
    m = g.derive({"floor.height": 4.0})
    assert len([t for t in m.terminals if t.label == "window"]) == 16


MEMO = """grammar T { method main() { rules {
    Axiom::useattributes("t.properties", "t") s(4, 2, 1){a};
    a::repeat("x", 1){cell};
    cell : scope.tx < 1.5 : useattributes("u.properties", "u"){x};
    cell::{x};
    x::split("y", {@w * 0.25, flt(1)}){j3d.terminal, j3d.terminal};
} } }"""


def test_an_argument_kept_for_one_shape_is_not_used_for_a_shape_with_other_attributes(tmp_path):
    """The operation arguments that do not read the scope are evaluated once per method
    activation and attributes: two tiles with another properties file must split elsewhere."""
    from workbench.psml import Grammar

    (tmp_path / "t.properties").write_text("t.w = 4\n")
    (tmp_path / "u.properties").write_text("u.w = 2\n")
    m = Grammar(MEMO, str(tmp_path / "t.psml")).derive()
    # tiles at x = 0, 1 read u.w = 2 (pieces 0.5 and 1.5 high), tiles at x = 2, 3 t.w = 4 (1 and 1)
    got = sorted((float(t.origin[0]), float(t.origin[1]), float(t.size[1])) for t in m.terminals)
    want = sorted([(x, 0.0, 0.5) for x in (0, 1)] + [(x, 0.5, 1.5) for x in (0, 1)]
                  + [(x, 0.0, 1.0) for x in (2, 3)] + [(x, 1.0, 1.0) for x in (2, 3)])  # fmt: skip
    assert got == want


def test_kept_arguments_cost_the_steps_their_evaluation_costs(tmp_path, monkeypatch):
    """The step budget ends a derivation at the same place whether the arguments were kept or
    evaluated on every use (the interpreter without its memo)."""
    from workbench.psml import Grammar, Limits, PSMLError

    (tmp_path / "t.properties").write_text("t.w = 4\n")
    (tmp_path / "u.properties").write_text("u.w = 2\n")

    def outcome(n, memo):
        g = Grammar(MEMO, str(tmp_path / "t.psml"), limits=Limits(max_steps=n))
        if not memo:
            monkeypatch.setattr(g.interpreter, "shape_free", frozenset())
        try:
            return len(g.derive().terminals)
        except PSMLError as e:
            return str(e)

    results = [(outcome(n, True), outcome(n, False)) for n in range(20, 140)]
    assert all(a == b for a, b in results), [(n, a, b) for n, (a, b) in zip(range(20, 140), results) if a != b]
    # the range covers both: budgets that end the derivation and ones it fits in
    assert any(isinstance(a, str) and "evaluation steps" in a for a, _ in results)
    assert any(a == 8 for a, _ in results)


def test_kept_arguments_do_not_keep_the_frames_they_came_from(monkeypatch):
    """The memo holds the last value per argument, so a frame is freed once its shapes are
    expanded, as without the memo: a recursive method with big locals peaks at about the same
    memory either way (keeping every frame's value had it 10× higher)."""
    import tracemalloc

    from workbench.psml import Grammar

    text = """grammar T { method f(n, s) { t = s + "x"; u = t + n;
      rules { parent : n > 0 : t(0, 0, 0) split("x", {flt(1), flt(1)}){f(n - 1, s), f(n - 1, s)};
              parent::t(0.1, 0, 0) s(1, 1, 1){j3d.terminal}; } }
      method main() { s = "a"; for (i = 0; i < 12; i++) { s = s + s; } rules { Axiom::s(10, 1, 1) {f(9, s)}; } } }"""

    def peak(memo: bool) -> int:
        g = Grammar(text, "t.psml")
        if not memo:
            monkeypatch.setattr(g.interpreter, "shape_free", frozenset())
        tracemalloc.start()
        try:
            assert len(g.derive().terminals) == 2**9
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    without, kept = peak(False), peak(True)
    assert kept < 1.5 * without, (kept, without)


def test_check_warns_at_a_parameter_the_defaults_never_read(tmp_path):
    # @tall is read only when @h > 2, and h is 1 in the properties: the derivation at the defaults
    # never reads it, so θg lacks it; check says where it is and why
    from workbench.psml import Grammar

    (tmp_path / "p.properties").write_text("h = 1\ntall = 3\n")
    text = """grammar T { method main() { rules {
        Axiom::useattributes("p.properties", "") s(1, @h, 1){a};
        a : @h > 2 : s(1, @tall, 1){b};
        a::{j3d.terminal};
        b::{j3d.terminal};
    } } }"""
    g = Grammar(text, str(tmp_path / "t.psml"), base_dir=tmp_path)
    assert g.parameters.names == ("h",)
    (w,) = [w for w in g.check().warnings if "is not read" in w.message]
    assert (w.line, w.column) == (3, 27) and w.message.startswith("@tall is not read at the properties' values")
    assert str(w).startswith(f"{tmp_path / 't.psml'}:3:27: warning: @tall")
    # with h = 3 the branch applies: tall is a parameter and nothing is said
    (tmp_path / "p.properties").write_text("h = 3\ntall = 3\n")
    g = Grammar(text, str(tmp_path / "t.psml"), base_dir=tmp_path)
    assert g.parameters.names == ("h", "tall")
    assert not [w for w in g.check().warnings if "is not read" in w.message]


@pytest.mark.parametrize("path", sorted(GRAMMARS.glob("*.psml")), ids=lambda p: p.name)
def test_every_shipped_grammar_parameter_is_read_at_its_defaults(path):
    # artdeco.psml read @attic.window.height only for an attic without a continuous balcony, which
    # its properties' band.upper = 1 is not: no fit could move the attic's windows
    g = load_grammar(path)
    assert not [str(w) for w in g.check().warnings if "is not read" in w.message]


def test_a_symbol_without_a_rule_is_a_warning_at_the_successor_that_names_it():
    from workbench.psml import Grammar

    text = """grammar T { method main() { rules {
        Axiom::I("box", {1, 1, 1}){body};
        body::split("x", {flt(1), flt(1)}){left, rigth};
        left::{j3d.terminal};
        right::{j3d.terminal};
    } } }"""
    g = Grammar(text, "t.psml")
    (w,) = [w for w in g.check().warnings if "no applicable rule" in w.message]
    # line 3, the column of `rigth` in it (1-based), counted here by hand from the text above
    assert (w.line, w.column) == (3, 50), (w.line, w.column)
    assert str(w) == "t.psml:3:50: warning: symbol 'rigth' has no applicable rule: it becomes a terminal"
