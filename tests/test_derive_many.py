"""Grammar.derive_many against Grammar.derive, bit for bit, on every grammar the project ships.

θ are drawn both far apart (repeat counts and conditions differ: the batch splits into groups)
and close together (one group): each lane's terminals must equal its own derivation's exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import DATASETS, GRAMMARS

from workbench import load_grammar
from workbench.model import ModelBatch, ModelGroup
from workbench.psml import PSMLError
from workbench.scene import load_scene

FIELDS = ("origin", "axes", "size", "prim_lo", "prim_hi", "clip_lo", "clip_hi")


def _bits(model):
    return [(t.label, t.symbol, t.primitive, t.void, t.color, *(getattr(t, f).tobytes() for f in FIELDS))
            for t in model.terminals], model.parameters  # fmt: skip


def _grammars():
    out = [(n, load_scene(DATASETS / n).grammar) for n in ("three_blocks", "facade", "house", "mug", "silo")]
    return out + [(n, load_grammar(GRAMMARS / f"{n}.psml")) for n in ("artdeco", "artdeco_groups", "artdeco_lattice",
                                                                   "building_mass")]


@pytest.mark.parametrize("name,grammar", _grammars(), ids=lambda x: x if isinstance(x, str) else "")
def test_derive_many_is_derive_bit_for_bit(name, grammar):
    ps = grammar.parameters
    rng = np.random.default_rng(5)
    far = [ps.from_unit(rng.uniform(0, 1, len(ps))) for _ in range(24)]
    close = [ps.clip(ps.values + 2e-3 * (ps.upper - ps.lower) * rng.standard_normal(len(ps))) for _ in range(24)]
    for thetas in (far, close):
        many = grammar.derive_many(np.array(thetas))
        assert len(many) == len(thetas)
        for theta, m in zip(thetas, many):
            assert _bits(m) == _bits(grammar.derive(ps.as_dict(theta)))


def test_lanes_that_disagree_are_split():
    """house's chimney appears only when the roof is tall enough: one batch, two structures."""
    g = load_scene(DATASETS / "house").grammar
    low = g.parameters.as_dict(g.parameters.values) | {"house.roofheight": 1.0}
    high = low | {"house.roofheight": 3.0}
    a, b, c = g.derive_many([low, high, low])
    assert len(b.terminals) > len(a.terminals)  # the chimney's stack
    assert _bits(a) == _bits(c) == _bits(g.derive(low)) and _bits(b) == _bits(g.derive(high))


def test_a_failing_lane_raises_its_own_error(tmp_path):
    from workbench.psml import Grammar

    (tmp_path / "t.properties").write_text("t.w = 4\n")
    text = """grammar T { method main() { rules {
        Axiom::I("box", {1, 1, 1}){a};
        a::useattributes("t.properties", "t") s(@w, 1, 1){b};
        b::repeat("x", 1 / (@w - 2)){c};
        c::{j3d.terminal};
    } } }"""
    grammar = Grammar(text, str(tmp_path / "t.psml"))
    with pytest.raises(PSMLError) as one:
        grammar.derive({"t.w": 2.0})
    with pytest.raises(PSMLError) as many:
        grammar.derive_many([{"t.w": 4.0}, {"t.w": 2.0}, {"t.w": 5.0}])
    assert str(many.value) == str(one.value)
    assert "division by zero" in str(one.value)
    ok = grammar.derive_many([{"t.w": 4.0}, {"t.w": 5.0}])  # tiles of 1/2 over 4, of 1/3 over 5
    assert [len(m.terminals) for m in ok] == [8, 15]


@pytest.mark.parametrize("rules,values", [
    # a comp() thickness that differs per lane (the lane axis must not meet x, y, z)
    ('a::comp("faces", @th){f1, f2, f3, f4, f5, f6};', [{"t.th": 0.1}, {"t.th": 0.2}]),
    ('a::comp("faces", @th){f1, f2, f3, f4, f5, f6};', [{"t.th": 0.1}, {"t.th": 0.2}, {"t.th": 0.3}]),
    # what one derivation refuses, a batch refuses with the same words
    ('a : (@w > 100) == 0 : {b}; a::{c};', [{"t.w": 4.0}, {"t.w": 5.0}]),
    ('a::repeat("x", 1e-5){c};', [{"t.w": 4.0}, {"t.w": 5.0}]),
    # numbers, booleans and lists printed into labels read as one derivation prints them
    ('a::label("w" + (@w > 1)){j3d.terminal};', [{"t.w": 4.0}, {"t.w": 5.0}]),
    ('a::label("w" + {@w, 1}){j3d.terminal};', [{"t.w": 4.0}, {"t.w": 5.0}]),
    # a piece with no room left in any lane: the piece before it keeps its own end (once, that
    # end was an array of the batch the vanished piece's size was added to, in place)
    ('a::split("x", {@w, 1, flt(1)}){b, c, d};', [{"t.w": 4.0}, {"t.w": 5.0}]),
    # a piece that vanishes in some lanes only: kept, absent there
    ('a::split("x", {@w - 4, 1, flt(1)}){b, c, d};', [{"t.w": 4.0}, {"t.w": 5.0}, {"t.w": 4.0}]),
    # lanes that disagree on a rule and on a repeat count: the shape forks, and forks again
    ('a : @w > 4.5 : repeat("x", 1){b}; a::split("x", {1, flt(1)}){b, c}; b : scope.tx > 1.5 : {d};'
     'b::repeat("y", 1 / @w){e};', [{"t.w": 4.0}, {"t.w": 5.0}, {"t.w": 6.0}, {"t.w": 4.2}]),
    # Math functions computed for all lanes at once give one derivation's bits: ±0 from ceil and
    # floor as float(math.ceil(…)) gives it, min/max keeping the first of equal arguments
    ('a::s(Math.ceil(@w - 4.5), Math.max(-(@w - 4), 0), Math.floor(-(@w - 4) * 0)){b}; b::{j3d.terminal};',
     [{"t.w": 4.0}, {"t.w": 5.0}]),
    ('a::s(Math.min(@w - 4, -(@w - 4)) + 1, Math.round(@w - 4.5) + 1, Math.abs(4 - @w)){b}; b::{j3d.terminal};',
     [{"t.w": 4.0}, {"t.w": 4.5}, {"t.w": 5.0}]),
    # a parameter read before a fork keeps its first value in the lanes that then derive alone,
    # though a later useattributes file holds another
    ('a::s(@w, @d, 1){b}; b : @w > 4.5 : {c}; b::{c}; c::useattributes("u.properties", "t") s(@d, 1, 1){j3d.terminal};',
     [{"t.w": 4.0}, {"t.w": 5.0}, {"t.w": 6.0}]),
    # lanes 1 and 2 fail on different lines: the error is lane 1's, as deriving in order gives
    ('a : @w > 10 : split("x", {1 / (@w - 20), flt(1)}){b, c}; a::split("x", {1 / (@w - 5), flt(1)}){b, c};',
     [{"t.w": 5.0}, {"t.w": 20.0}, {"t.w": 2.0}, {"t.w": 30.0}]),
])  # fmt: skip
def test_a_batch_does_what_each_derivation_does(tmp_path, rules, values):
    from workbench.psml import Grammar

    (tmp_path / "t.properties").write_text("t.w = 4\nt.th = 0.1\nt.d = 0.3\n")
    (tmp_path / "u.properties").write_text("t.d = 0.7\n")
    g = Grammar('grammar T { method main() { rules {\n Axiom::useattributes("t.properties", "t") s(@w, 1, 1){a};\n'
                + rules + "\n} } }", str(tmp_path / "t.psml"))  # fmt: skip
    alone = []
    for v in values:
        try:
            alone.append(_bits(g.derive(v)))
        except PSMLError as err:
            alone.append(str(err))
    first_error = next((a for a in alone if isinstance(a, str)), None)
    if first_error is None:
        assert [_bits(m) for m in g.derive_many(values)] == alone
    else:
        with pytest.raises(PSMLError) as err:
            g.derive_many(values)
        assert str(err.value) == first_error


def test_a_shape_left_in_one_lane_is_derived_as_that_lane_alone(tmp_path, monkeypatch):
    """Forks that leave a single lane hand its subtree to a plain derivation of that lane: the
    lane's values of locals, method arguments, fields and geometry must come across, and only
    the lane that reads a parameter there may list it."""
    from workbench.psml import Grammar, batch

    (tmp_path / "t.properties").write_text("t.w = 4\nt.d = 0.3\nt.e = 2\n")
    g = Grammar("""grammar T {
        k = 0.25;
        method Cell(double n, z) {
            double m = n * k + z;
            parts = {rel(m * 0.1), flt(1)};
            rules {
                parent : m > 1.6 : split("x", {m, flt(1)}){a, b};
                parent::useattributes("t.properties", "t") repeat("y", 1 / @e){a};
                a::t(0, m * 0.1, 0) r("y", m * 30) s(0.5, 1, 1){j3d.terminal};
                b::s(1, @d, 1) split("y", parts){j3d.terminal, j3d.terminal};
            }
        }
        method main() { rules {
            Axiom::useattributes("t.properties", "t") s(@w, 2, 1){top};
            top : @w > 4.5 : repeat("x", 1 / @w){c};
            top::split("x", {flt(1), flt(2)}){c, c};
            c::{Cell(@w, scope.tx)};
        } } }""", str(tmp_path / "t.psml"))  # fmt: skip
    values = [{"t.w": w, "t.e": e} for w, e in ((4.0, 2.0), (5.0, 3.0), (4.2, 4.0), (6.0, 2.5), (7.0, 1.0))]
    handed = []
    solo = batch._BatchRun._solo
    monkeypatch.setattr(batch._BatchRun, "_solo", lambda self, item, lane, *a: handed.append(lane) or
                        solo(self, item, lane, *a))  # fmt: skip
    many = g.derive_many(values)
    assert handed  # the forks did leave single lanes
    assert [_bits(m) for m in many] == [_bits(g.derive(v)) for v in values]
    assert [("t.d" in m.parameters, "t.e" in m.parameters) for m in many] == [
        ("t.d" in g.derive(v).parameters, "t.e" in g.derive(v).parameters) for v in values]


@pytest.mark.parametrize("name,grammar", _grammars(), ids=lambda x: x if isinstance(x, str) else "")
def test_a_model_batch_draws_what_its_models_draw(name, grammar):
    """derive_models keeps a batch as arrays per group of lanes; its triangles (labels, which
    terminal, how many per model, in model order) are those of the models derived one by one."""
    from workbench.geometry import indexed_triangles_many

    ps = grammar.parameters
    rng = np.random.default_rng(11)
    far = [ps.from_unit(rng.uniform(0, 1, len(ps))) for _ in range(10)]
    close = [ps.clip(ps.values + 2e-3 * (ps.upper - ps.lower) * rng.standard_normal(len(ps))) for _ in range(6)]
    values = [ps.as_dict(t) for t in far + close]
    batch = grammar.derive_models(values)
    alone = [grammar.derive(v) for v in values]
    if name in ("three_blocks", "facade", "house", "artdeco"):  # one walk, several structures
        assert len({len(m.terminals) for m in alone}) > 1
    assert [_bits(m) for m in batch] == [_bits(m) for m in alone]
    ids = {lab: k + 1 for k, lab in enumerate(dict.fromkeys(lab for m in alone for lab in m.labels))}
    want = [indexed_triangles_many([m], ids) for m in alone]
    # and groups that must be put back in order: the models alone, last first, the walk's group split
    regrouped = ModelBatch([*((np.array([k]), ModelGroup.of(m)) for k, m in reversed(list(enumerate(alone[:5])))),
                            (np.arange(5, len(alone)), grammar.derive_models(values[5:]).groups[0][1])])  # fmt: skip
    for b in (batch, regrouped):
        _arrays_are_the_models(b, alone)
        tris, lab, index, counts = indexed_triangles_many(b, ids)
        assert counts == [w[3][0] for w in want]
        starts = np.cumsum([0, *counts])
        for k, (t, i, j, _) in enumerate(want):
            sl = slice(starts[k], starts[k + 1])
            assert tris[sl].tobytes() == t.tobytes() and (lab[sl] == i).all() and (index[sl] == j).all()


def _arrays_are_the_models(batch, alone):
    """ModelBatch.arrays(i) is model i's terminals stacked, bit for bit, without building it; equal
    keys mean the same terminals (label, primitive, void) in the same order."""
    kinds = {}
    for i, m in enumerate(alone):
        key, arrays = batch.arrays(i)
        for f in FIELDS:
            want = np.array([getattr(t, f) for t in m.terminals]).reshape(-1, *((3, 3) if f == "axes" else (3,)))
            assert arrays[f].shape == want.shape and arrays[f].tobytes() == want.tobytes(), f
        kinds.setdefault(key, set()).add(tuple((t.label, t.primitive, t.void) for t in m.terminals))
    assert all(len(k) == 1 for k in kinds.values())


def test_model_arrays_of_lanes_missing_a_terminal(tmp_path):
    """A piece that vanishes in some lanes of one group: those lanes' arrays leave it out."""
    from workbench.psml import Grammar

    (tmp_path / "t.properties").write_text("t.w = 4\n")
    g = Grammar('grammar T { method main() { rules {\n Axiom::useattributes("t.properties", "t") s(@w, 1, 1){a};\n'
                'a::split("x", {@w - 4, 1, flt(1)}){b, c, d};\n} } }', str(tmp_path / "t.psml"))  # fmt: skip
    values = [{"t.w": 4.0}, {"t.w": 5.0}, {"t.w": 4.0}, {"t.w": 4.5}]
    batch = g.derive_models(values)
    alone = [g.derive(v) for v in values]
    assert [len(m.terminals) for m in alone] == [2, 3, 2, 3]
    assert len(batch.groups) == 1 and batch.groups[0][1].present is not None  # one group, a mask
    _arrays_are_the_models(batch, alone)
    keys = [batch.arrays(i)[0] for i in range(4)]
    assert keys[0] == keys[2] and keys[1] == keys[3] and keys[0] != keys[1]
