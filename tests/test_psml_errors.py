"""Every error kind carries FILE:LINE:COL and a caret; hostile input never escapes as another error."""

import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from psml_util import program

from workbench.psml import Grammar, Limits, PSMLError, parse, parse_properties
from workbench.psml.properties import ParameterSet, format_properties, make_parameter

from conftest import GRAMMARS  # isort: skip

ALG1 = (GRAMMARS / "building_mass.psml").read_text()


def error_of(text: str, **kw) -> PSMLError:
    with pytest.raises(PSMLError) as info:
        Grammar(text, "bad.psml", base_dir=GRAMMARS, **kw).derive()
    return info.value


def at(rules_line: str, needle: str) -> tuple[int, int]:
    """Line and column of ``needle`` in the program built around ``rules_line``."""
    text = program(rules_line)
    for n, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return n, line.index(needle) + 1
    raise AssertionError(needle)


CASES = [
    ('Axiom::i("box", {1, 1, 1}{a};', "{a}", "unexpected"),
    ("Axiom::foo(1){a};", "foo", "unknown operation 'foo'"),
    ('Axiom::i("box", {w, 1, 1}){a};', "w,", "unknown name 'w'"),
    ('Axiom::split("q", {1}){a};', '"q"', "bad axis"),
    ("Axiom::t(1, 2){a};", "t(", "takes 3 argument"),
    ('Axiom::split("x", {0.5, 0.5}){a};', "Axiom", "2 size(s) but 1 successor"),
    ('Axiom::i("pyramid"){a};', '"pyramid"', "unknown primitive"),
    ('Axiom::repeat("x", 0){a};', "0)", "repeat size must be > 0"),
    ("Axiom::s(1 / 0, 1, 1){a};", "1 / 0", "division by zero"),
    ("Axiom::{nothere()};", "nothere", "unknown method"),
    ("Axiom : 1 + 1 : {a};", "1 + 1", "condition must be true or false"),
    ('Axiom::i("box", {@w, 1, 1}){a};', "@w", "no useattributes"),
    ('Axiom::split("x", {1}){a} color(1,0,0);', "color", "unexpected"),
    ('Axiom::split("x", {1}) color(1, 0, 0){a};', "color", "must be the last operation"),
    # shares summing to ∞ once made pieces of NaN size and a ValueError at the next repeat()
    ('Axiom::s(10, 1, 1) split("x", {flt(1e308), flt(1e308)}){a, b}; a::repeat("x", 1){c};', "{flt",
     "flt() sizes of this split add up beyond the largest number"),
]


@pytest.mark.parametrize("rules,needle,message", CASES)
def test_error_position_and_caret(rules, needle, message):
    err = error_of(program(rules))
    line, col = at(rules, needle)
    assert message in err.message
    assert (err.file, err.line, err.column) == ("bad.psml", line, col)
    text = str(err)
    assert text.startswith(f"bad.psml:{line}:{col}: ")
    caret_line = text.splitlines()[2]
    assert caret_line.index("^") == col - 1 + 4


def test_missing_property_names_key_file_and_closest():
    text = ALG1.replace("@westwidth", "@westwidht")
    err = error_of(text)
    assert "missing property 'building.westwidht'" in err.message
    assert "building.properties" in err.message and "building.westwidth" in err.hint
    assert (err.line, err.column) == (6, 35)  # the @ of @westwidht


def test_depth_and_shape_limits_stop_with_error():
    err = error_of(program("Axiom::{Axiom};"))
    assert "deeper than 64" in err.message
    err = error_of(program('Axiom::i("box", {1000, 1, 1}) repeat("x", 0.001){a};'),
                   limits=Limits(max_shapes=1000))  # fmt: skip
    assert "tiles" in err.message
    err = error_of(program("Axiom::{a, a}; a::{b, b}; b::{c, c}; c::{d, d};"),
                   limits=Limits(max_shapes=10))  # fmt: skip
    assert "more than 10 shapes" in err.message
    extra = "method M() { double x = 0; for (int i = 0; i < 1e12; i++) { x = x + 1; } }"
    err = error_of(f"grammar T {{ {extra} method main() {{ rules {{ Axiom::{{m()}}; }} }} }}")
    assert "evaluation steps" in err.message


def test_deep_nesting_is_an_error_not_a_crash():
    for text in ["(" * 20000, "grammar G { double x = " + "(" * 20000 + "1" + ")" * 20000 + "; }",
                 "grammar G { double x = " + "-" * 20000 + "1; }",
                 "grammar G { double x = " + "1+" * 20000 + "1; }"]:  # fmt: skip
        with pytest.raises(PSMLError) as info:
            Grammar(text, "deep.psml").derive()
        assert info.value.file == "deep.psml"


def test_properties_syntax_and_round_trip():
    p = parse_properties("# c\n! c\na = 1\nb: 2\nc 3\nd = 4\\\n   5\ne\\ f = 6\n", "x.properties")
    assert p.values == {"a": "1", "b": "2", "c": "3", "d": "45", "e f": "6"}
    assert p.positions["b"] == (4, 4)
    params = ParameterSet((make_parameter("a.b", 2.5, parse_properties("a.b.min=1\na.b.fixed=true")),
                           make_parameter("c", -0.5)))  # fmt: skip
    back = parse_properties(format_properties(params))
    again = ParameterSet(tuple(make_parameter(n, back.number(n), back) for n in params.names))
    assert again == params
    assert params.params[0].min == 1 and params.params[0].fixed
    assert (params.params[1].min, params.params[1].max) == (-1.5, 0.5)
    # the default step is a thousandth of the range, written as one: (4.5 − 2.4) / 1000 in floats
    # is 0.0021000000000000003, which the file said
    noisy = make_parameter("floor.height", 3.5, parse_properties("floor.height.min = 2.4\nfloor.height.max = 4.5"))
    assert "floor.height.step = 0.0021\n" in format_properties(ParameterSet((noisy,)))


def test_bad_property_value_is_positioned(tmp_path):
    (tmp_path / "p.properties").write_text("p.w = 4\np.h = tall\n")
    text = program('Axiom::useattributes("p.properties", "p") s(@w, @h, 1){a};')
    with pytest.raises(PSMLError) as info:
        Grammar(text, "t.psml", base_dir=tmp_path).derive()
    assert info.value.line == 2 and info.value.column == 7 and "not a finite number" in str(info.value)


def _never_escapes(text) -> None:
    try:
        Grammar(text, "fuzz.psml", base_dir=GRAMMARS, limits=Limits(max_shapes=2000)).derive()
    except PSMLError as e:
        assert e.file == "fuzz.psml"


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data):
    _never_escapes(data.decode("latin-1"))
    try:
        parse(data, "fuzz.psml")
    except PSMLError:
        pass


TOKENS = list("{}()[];:,.@+-*/%!<>=?\"") + ["&&", "||", "==", "rules", "method", "grammar",
          "split", "i", "repeat", "comp", "x", "1", "0", "-1", "1e9", '"x"', '"box"', "scope.sx",
          "rel", "flt", "void()", "j3d.terminal", "\n", " "]  # fmt: skip


@FUZZ
@given(st.lists(st.tuples(st.integers(0, len(ALG1)), st.sampled_from(TOKENS + list(string.digits)),
                          st.booleans()), max_size=6))  # fmt: skip
def test_fuzz_mutated_algorithm1(edits):
    text = ALG1
    for pos, tok, delete in edits:
        pos = min(pos, len(text))
        text = text[:pos] + ("" if delete else tok) + text[pos + (3 if delete else 0) :]
    _never_escapes(text)


EXPRS = st.recursive(
    st.sampled_from(["1", "0", "2.5", "scope.sx", "@width", "true", '"s"', "-3", "1e308"]),
    lambda e: st.one_of(
        st.tuples(e, st.sampled_from(["+", "-", "*", "/", "%", "<", "==", "&&", "||"]), e).map(
            lambda t: f"({t[0]} {t[1]} {t[2]})"),
        st.tuples(e, e).map(lambda t: f"Math.pow({t[0]}, {t[1]})"),
        e.map(lambda x: f"!{x}"),
    ), max_leaves=12)  # fmt: skip


@FUZZ
@given(EXPRS, EXPRS, st.sampled_from(['split("x", {A, B}){a, b}', 'i("box", {A, B, 1}){a}',
                                      'repeat("y", A){a}', 'r("x", A) t(B, 0, 0){a}',
                                      'comp("faces", A){a, b}']))  # fmt: skip
def test_fuzz_generated_programs(a, b, op):
    rules = ('Axiom::useattributes("building.properties", "building"){m}; m::'
             + op.replace("A", a).replace("B", b) + "; a::{j3d.terminal};")  # fmt: skip
    _never_escapes(program(rules))


def test_a_parameter_written_without_its_at_sign_is_told_to_add_it():
    text = ALG1.replace("{@width,", "{width,", 1)  # useattributes(…, "building") prefixes it
    assert text != ALG1
    e = error_of(text)
    assert e.message == "unknown name 'width'" and e.line is not None
    assert e.hint.startswith("write @width: a parameter is read with @")
    assert text.splitlines()[e.line - 1][e.column - 1:].startswith("width,")


def test_a_missing_semicolon_is_named_at_the_end_of_its_line():
    text = ALG1.replace("{mainmass};", "{mainmass}", 1)
    assert text != ALG1
    e = error_of(text)
    line = text.splitlines()[e.line - 1]
    assert e.message == f"missing ';' at the end of line {e.line}" and line.rstrip().endswith("{mainmass}")
    assert e.column == len(line.rstrip()) + 1 and e.hint == f"line {e.line + 1} starts a new statement"


def test_a_brace_never_closed_is_pointed_at_when_the_text_ends():
    text = 'grammar T {\n    method main() {\n        rules {  // { in a comment\n            a::{j3d.terminal};\n'
    text += '            b::label("}"){j3d.terminal};\n        }\n'  # a } in a string closes nothing
    e = error_of(text)
    assert e.message.startswith("unexpected end of input")
    # two braces open at the end: `grammar T {` (line 1, column 11) and `main() {` (line 2, column 19);
    # the innermost one is named
    assert e.hint == "the '{' at line 2, column 19 is never closed", e.hint
    assert text.splitlines()[1][18] == "{"


def test_a_grammar_copied_away_from_its_properties_file_says_where_to_put_it(tmp_path):
    """A new user copied house.psml out of grammars/: its useattributes() file was not found, with
    no hint, and --properties did not help. The error now says what to copy where."""
    from conftest import GRAMMARS

    from workbench.psml import PSMLError, load_grammar

    (tmp_path / "house.psml").write_text((GRAMMARS / "house.psml").read_text())
    with pytest.raises(PSMLError) as info:
        load_grammar(tmp_path / "house.psml").check()
    e = info.value
    assert e.message == f"properties file 'house.properties' not found (looked in {tmp_path})"
    assert e.hint == ("copy house.properties into that folder (the shipped grammars' files are in grammars/); "
                      "--properties adds a layer over it, it does not replace it")


def test_a_quote_cut_to_a_width_keeps_the_caret_under_its_character():
    """The page's panel quotes ~40 characters: a wrapped line put the caret under another word."""
    line = "            column::split(\"y\", {flt(1), @window.heigth, flt(1)}){wall, window, wall};"
    col = line.index("@") + 1
    e = PSMLError("missing property 'window.heigth'", file="f.psml", line=2, column=col, source=f"x\n{line}\n")
    whole = e.format().splitlines()  # 86 characters: quoted whole, as the terminal shows it
    assert whole[1] == "    " + line and whole[2].index("^") == whole[1].index("@")
    cut = e.format(width=36).splitlines()
    assert cut[1] == '    …lit("y", {flt(1), @window.heigth, fl…'  # 36 around the caret, its indentation gone
    assert cut[2] == " " * cut[1].index("@") + "^"
    short = PSMLError("m", file="f.psml", line=1, column=3, source="    ab cd\n").format(width=36).splitlines()
    assert short[1:] == ["        ab cd", "      ^"]  # within the width: as it is


def test_a_quote_counts_wide_characters_as_two_cells_and_a_column_past_the_end_stays_by_the_line():
    from workbench.psml.errors import quote

    line = '    label = "' + "窓" * 30 + '" )'  # 30 CJK characters: 60 cells
    cut, caret = quote(line, len(line), 36)  # the caret under the last ")"
    assert cut == "…" + "窓" * 16 + '" )' and caret == 1 + 32 + 2  # 36 cells: 1 + 32 + 3
    assert quote("ab", 10, 36) == ("ab", 2)  # column 10 of a 2-character line: just after it
