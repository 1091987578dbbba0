"""Hostile and careless input: every derivation is bounded, and bad files give the correct value
or a one-line error naming the file (and line:col) — never a wrong number, a traceback or a hang."""

import struct
import sys
import zlib

import numpy as np
import pytest
from conftest import DATASETS, run_cli, scene_copy
from PIL import Image
from psml_util import derive, program

from workbench.likelihood import EPS, load_likelihoods
from workbench.psml import Grammar, Limits, PSMLError, parse_properties
from workbench.psml.properties import make_parameter
from workbench.scene import load_scene
from workbench.viewer.inputs import InputError, read_upload

# -- derivation work is bounded -----------------------------------------------------------------


def _check_file(tmp_path, text: str):
    path = tmp_path / "hostile.psml"
    path.write_text(text)
    return run_cli("check", path, timeout=10)  # a hang fails the test (TimeoutExpired)


def test_conditions_count_towards_the_step_budget(tmp_path):
    conds = "".join(f"            a : scope.sx > {k + 2} : {{b}};\n" for k in range(300))
    text = program('Axiom::i("box", {300, 1, 300}) repeat("x", 1){row};\n'
                   'row::repeat("z", 1){a};\n' + conds + "a::{j3d.terminal};")  # 90,000 shapes × 300
    rc, _, err = _check_file(tmp_path, text)
    assert rc == 1 and "derivation took more than 1,000,000 evaluation steps" in err, err
    assert err.startswith(f"{tmp_path / 'hostile.psml'}:")


def test_strings_and_lists_cannot_double_forever(tmp_path):
    grow = "method M() { String s = \"ab\"; for (int i = 0; i < 64; i++) { s = s + s; } rules { parent::{j3d.terminal}; } }"
    rc, _, err = _check_file(tmp_path, f"grammar T {{ {grow} method main() {{ rules {{ Axiom::{{m()}}; }} }} }}")
    assert rc == 1 and "string longer than 10,000 characters" in err, err
    grow = "method M() { var l = {1}; for (int i = 0; i < 64; i++) { l = {l, l}; } rules { parent::{j3d.terminal}; } }"
    rc, _, err = _check_file(tmp_path, f"grammar T {{ {grow} method main() {{ rules {{ Axiom::{{m()}}; }} }} }}")
    assert rc == 1 and "a list cannot hold a list" in err, err


def test_the_models_triangles_are_bounded(tmp_path):
    text = program('Axiom::i("box", {2000, 1, 1}) repeat("x", 1){a}; a::i("sphere"){j3d.terminal};')
    rc, _, err = _check_file(tmp_path, text)
    assert rc == 1 and "the model would have more than 4,000,000 triangles" in err, err


def test_running_out_of_memory_is_a_positioned_error(tmp_path):
    # a real MemoryError: the child process gets 150 MB more address space than it starts with
    text = program('Axiom::i("box", {100000, 1, 1}) repeat("x", 1){a};\na::split("y", {0.5, 0.5}){b, b};')
    (tmp_path / "m.psml").write_text(text)
    code = f"""
import resource, sys
from workbench.psml import Grammar, Limits, PSMLError
vm = int(open("/proc/self/statm").read().split()[0]) * 4096
resource.setrlimit(resource.RLIMIT_AS, (vm + 150_000_000, vm + 150_000_000))
try:
    Grammar(open({str(tmp_path / "m.psml")!r}).read(), "m.psml", limits=Limits(max_shapes=10**7, max_steps=10**9)).derive()
except PSMLError as e:
    print(e.where, e.message)
"""
    import subprocess

    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    # at the rule being applied when memory ran out: the repeat (line 5, indented by program())
    # or the split (line 6, column 1)
    assert p.stdout.strip() in ("m.psml:5:13 derivation ran out of memory",
                                "m.psml:6:1 derivation ran out of memory"), (p.stdout, p.stderr[-500:])


def test_a_time_budget_and_a_cancel_flag_stop_a_derivation():
    import threading

    text = program('Axiom::i("box", {3000, 1, 1}) repeat("x", 1){a};\n'
                   + "".join(f"a : scope.sx > {k + 2} : {{b}};\n" for k in range(300)) + "a::{j3d.terminal};")
    g = Grammar(text, "slow.psml", limits=Limits(max_seconds=0.2, max_steps=10**9))
    with pytest.raises(PSMLError, match=r"derivation took longer than 0\.2 s"):
        g.derive()
    cancel = threading.Event()
    cancel.set()
    from workbench.psml.interp import DerivationCancelled

    with pytest.raises(DerivationCancelled, match="derivation cancelled"):
        Grammar(text, "slow.psml", limits=Limits(max_steps=10**9)).derivation(cancel=cancel)


# -- likelihood images in any mode --------------------------------------------------------------

VALUES = np.array([[0.0, 1.0, 0.5, 0.25]], np.float64)  # what each pixel means


def _save(tmp_path, name, im, fmt="PNG"):
    path = tmp_path / name
    im.save(path, format=fmt)
    return path


def _mode_images(tmp_path):
    v = VALUES[0]
    pal = Image.new("P", (4, 1))
    pal.putpalette([0, 0, 0, 255, 255, 255, 128, 128, 128, 64, 64, 64] + [0] * 756)
    pal.putdata([0, 1, 2, 3])
    return {
        "1-bit": (_save(tmp_path, "b.png", Image.fromarray(np.array([[0, 1, 1, 0]], bool))), [0, 1, 1, 0]),
        "8-bit": (_save(tmp_path, "l.png", Image.fromarray(np.round(VALUES * 255).astype(np.uint8))),
                  np.round(v * 255) / 255),
        "palette": (_save(tmp_path, "p.png", pal), [0, 1, 128 / 255, 64 / 255]),
        "16-bit": (_save(tmp_path, "i16.png", Image.fromarray(np.round(VALUES * 65535).astype(np.uint16))),
                   np.round(v * 65535) / 65535),
        "float": (_save(tmp_path, "f.tif", Image.fromarray(VALUES.astype(np.float32)), "TIFF"), v),
        "rgb": (_save(tmp_path, "c.png", Image.fromarray(np.stack([np.round(VALUES * 255).astype(np.uint8)] * 3, -1))),
                np.round(v * 255) / 255),
        "gray+alpha": (_save(tmp_path, "la.png", Image.fromarray(np.stack(
            [np.round(VALUES * 255).astype(np.uint8), np.zeros((1, 4), np.uint8)], -1), "LA")), np.round(v * 255) / 255),
    }  # fmt: skip


def test_likelihood_images_in_every_common_mode_mean_the_same_probabilities(tmp_path):
    for kind, (path, want) in _mode_images(tmp_path).items():
        lik = load_likelihoods({"background": path}, width=4, height=1)
        np.testing.assert_allclose(lik.prob[0, 0], np.clip(want, EPS, 1), atol=1e-6, err_msg=kind)


def test_likelihood_images_that_cannot_be_read_right_are_refused(tmp_path):
    bad = _save(tmp_path, "f2.tif", Image.fromarray(np.full((1, 4), 2.0, np.float32)), "TIFF")
    with pytest.raises(PSMLError) as info:
        load_likelihoods({"background": bad}, width=4, height=1)
    assert info.value.file == str(bad) and "values outside 0..1" in info.value.message
    lab = _save(tmp_path, "lab.tif", Image.new("LAB", (4, 1)), "TIFF")
    with pytest.raises(PSMLError, match="unsupported image mode 'LAB'"):
        load_likelihoods({"background": lab}, width=4, height=1)


def _bomb(width: int, height: int) -> bytes:
    """A real 1-bit PNG of ``width`` × ``height`` black pixels, a few hundred kB on disk."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\0" * (1 + (width + 7) // 8)
    z = zlib.compressobj(9)
    body = b"".join(z.compress(row * 500) for _ in range(height // 500)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


@pytest.mark.parametrize("side, message", [(9000, "more than the 67,108,864 allowed"),
                                           (30000, "decompression bomb")])  # fmt: skip
def test_a_decompression_bomb_is_refused_before_it_is_decoded(tmp_path, side, message):
    data = _bomb(side, side)
    assert len(data) < 2_000_000
    with pytest.raises(InputError) as info:
        read_upload("bomb.png", data, (480, 640), "RGBA")
    assert info.value.args[0].startswith("`bomb.png`:") and message in str(info.value)
    (tmp_path / "bomb.png").write_bytes(data)
    with pytest.raises(PSMLError, match=message):
        load_likelihoods({"background": tmp_path / "bomb.png"}, width=640, height=480)


# -- scene, camera and label values -------------------------------------------------------------


@pytest.mark.parametrize("entry, message", [
    ("eye = [nan, 10.0, 24.0]", "[camera] eye must be three finite numbers"),
    ("eye = [22.0, inf, 24.0]", "[camera] eye must be three finite numbers"),
    ("yfov_deg = nan", "[camera] yfov_deg must be a finite number"),
    ("width = 640.5", "[camera] width must be a whole number of pixels in 1..8192, got 640.5"),
    ("height = 1e13", "[camera] height must be a whole number of pixels in 1..8192, got 1e+13"),
    ("height = 9000", "[camera] height must be a whole number of pixels in 1..8192, got 9000"),
    # a 400-digit integer is valid TOML: it overflowed math.isfinite, a traceback
    (f"width = {10**400}", "[camera] width must be a whole number of pixels in 1..8192, got 100000… (401 digits)"),
    (f"eye = [{10**400}, 10.0, 24.0]", "[camera] eye must be three finite numbers, got [100000… (401 digits), 10"),
])  # fmt: skip
def test_camera_values_must_be_finite(tmp_path, entry, message):
    d = scene_copy(tmp_path)
    lines = (d / "scene.toml").read_text().splitlines()
    key = entry.split(" =")[0]
    lines = [entry if ln.startswith(key + " =") else ln for ln in lines]
    (d / "scene.toml").write_text("\n".join(lines) + "\n")
    with pytest.raises(PSMLError) as info:
        load_scene(d)
    assert message in info.value.message and info.value.file.endswith("scene.toml")


@pytest.mark.parametrize("value", ["nan", "inf", "1e9", "-1", "true"])
def test_blur_sigma_must_be_a_sane_number(tmp_path, value):
    d = scene_copy(tmp_path)
    toml = (d / "scene.toml").read_text()
    (d / "scene.toml").write_text(toml.replace("blur_sigma = 3.0", f"blur_sigma = {value}"))
    with pytest.raises(PSMLError, match=r"blur_sigma must be a number in \[0, 120\] pixels"):
        load_scene(d)


@pytest.mark.parametrize("old, new, message", [
    ('east = "likelihood/east.png"', 'east = "likelihood/east.png"\nEast = "likelihood/east.png"',
     "'east' and 'East' name the same label 'east'"),
    ('background = "likelihood/background.png"',
     'background = "likelihood/background.png"\nbg = "likelihood/background.png"',
     "'background' and 'bg' name the same label 'background'"),
])  # fmt: skip
def test_label_keys_that_collide_are_an_error(tmp_path, old, new, message):
    d = scene_copy(tmp_path)
    toml = (d / "scene.toml").read_text()
    assert old in toml
    (d / "scene.toml").write_text(toml.replace(old, new))
    with pytest.raises(PSMLError, match=message):
        load_scene(d)


# -- PSML text ----------------------------------------------------------------------------------

BAD = program('Axiom::i("box", {1, 1, 1}){a};\n            a::t(1, 2){b};')


def _where(text):
    with pytest.raises(PSMLError) as info:
        Grammar(text, "g.psml").derive()
    return info.value.line, info.value.column, str(info.value)


def test_bom_and_old_mac_line_endings_keep_positions():
    line, col, text = _where(BAD)
    assert (line, col) == (6, 16)  # the t( of a::t(1, 2)
    for variant in ("\ufeff" + BAD, BAD.replace("\n", "\r"), BAD.replace("\n", "\r\n")):
        got_line, got_col, got = _where(variant)
        assert (got_line, got_col) == (line, col)
        assert got.splitlines()[1:] == text.splitlines()[1:]  # the same source line and caret
    assert Grammar("\ufeff" + program('Axiom::i("box", {1, 1, 1}){a};'), "g.psml").derive().labels == ("a",)


def test_negative_split_sizes_yield_no_piece_and_take_no_room():
    m = derive('Axiom::i("box", {10, 1, 1}) split("x", {flt(1), -5, 2}){a, b, c};')
    sizes = {t.label: float(t.size[0]) for t in m.terminals}
    assert sizes == {"a": 8.0, "c": 2.0}  # by hand: the -5 piece is empty and lends no length
    m = derive('Axiom::i("box", {10, 1, 1}) split("x", {rel(-0.5), flt(1)}){a, b};')
    assert {t.label: float(t.size[0]) for t in m.terminals} == {"b": 10.0}
    g = Grammar(program('Axiom::i("box", {10, 1, 1}) split("x", {-1, flt(1)}){a, b}; b::{j3d.terminal};'), "g.psml")
    assert [w.message for w in g.derivation().warnings] == ["split size -1 is negative: its piece yields no shape"]


# -- properties ---------------------------------------------------------------------------------


@pytest.mark.parametrize("text, message, line", [
    ("a = 1\nb = 2\na = 3\n", "key 'a' is defined twice (first at line 1)", 3),
    ("a = 5\na.min = 0\na.max = 2\n", "a = 5 lies outside its own bounds [0, 2]", 1),
    ("a = 1\na.fixed = maybe\n", "value of 'a.fixed' must be true or false, got 'maybe'", 2),
    ("a = 1\na.fixed = yes\n", "value of 'a.fixed' must be true or false, got 'yes'", 2),  # PSML names only true
    ("a = 1\na.fixed = 1\n", "value of 'a.fixed' must be true or false, got '1'", 2),
    ("a = 1\na.fixed = off\n", "value of 'a.fixed' must be true or false, got 'off'", 2),
    ("a = 1\na.step = -0.1\n", "a.step must be > 0, got -0.1", 2),
])  # fmt: skip
def test_properties_mistakes_are_positioned_errors(text, message, line):
    with pytest.raises(PSMLError) as info:
        props = parse_properties(text, "p.properties")
        make_parameter("a", props.number("a"), props)
    assert info.value.message == message and info.value.line == line and info.value.file == "p.properties"


def test_a_scene_start_outside_its_bounds_names_its_file_and_line(tmp_path):
    d = scene_copy(tmp_path)
    init = (d / "init.properties").read_text()
    assert "building.width = 8.5\n" in init
    (d / "init.properties").write_text(init.replace("building.width = 8.5\n", "building.width = 99\n"))
    with pytest.raises(PSMLError) as info:
        load_scene(d)
    e = info.value
    assert e.file == str(d / "init.properties") and e.line == 2
    assert e.message == "building.width = 99 lies outside its own bounds [6, 14]"


def test_set_values_must_be_finite(capsys):
    # a malformed option: argparse's usage error and exit code 2, as for --gamma nan (it was 1)
    from workbench.cli import main

    for value in ("building.width=nan", "building.width", "=3", "building.width=abc"):
        with pytest.raises(SystemExit) as info:
            main(["render", str(DATASETS / "three_blocks"), "--set", value, "--out", "/nonexistent"])
        err = capsys.readouterr().err
        assert info.value.code == 2 and f"argument --set: {value!r}: expected NAME=NUMBER (a finite number)" in err


# -- what a red-team pass found ----------------------------------------------------------------


def test_void_terminals_and_rule_tables_count_towards_the_bounds(tmp_path):
    rc, _, err = _check_file(tmp_path, program(  # ~10⁵ × 10⁵ void tiles: shapes count, void or not
        'Axiom::repeat("x", 0.0000101){T};\nT::void() repeat("y", 0.0000101){j3d.terminal};'))
    assert rc == 1 and "derivation made more than 100,000 shapes" in err, err
    rules = "".join(f"            r{k}::{{j3d.terminal}};\n" for k in range(5000))  # a method of 5,000 rules
    text = ("grammar T {\n    method M() {\n        rules {\n            parent::{j3d.terminal};\n" + rules
            + "        }\n    }\n    method main() {\n        rules {\n"
            '            Axiom::i("box", {1000, 1, 1}) repeat("x", 1){m()};\n        }\n    }\n}\n')  # fmt: skip
    rc, _, err = _check_file(tmp_path, text)  # called once per tile: every rule it lists costs a step
    assert rc == 1 and "evaluation steps" in err, err


def test_a_crafted_manifest_cannot_delete_files_outside_the_output(tmp_path):
    victim, victim2 = tmp_path / "victim.txt", tmp_path / "victim2.txt"
    victim.write_text("precious")
    victim2.write_text("precious")
    out = tmp_path / "m1"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    (out / ".workbench-set.json").write_text(f'{{"files": ["{victim}", "../victim2.txt", "mine.txt"]}}')
    rc, _, err = run_cli("render", DATASETS / "three_blocks", "--out", out)
    assert rc == 0, err
    assert victim.read_text() == victim2.read_text() == "precious"
    assert (out / "mine.txt").read_text() == "keep" and (out / "labels.png").is_file()


def _cli(argv, capsys) -> tuple[int, str]:
    from workbench.cli import main

    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("argv, code, message", [
    (["fit", "SCENE", "--method", "gd", "--gamma", "nan", "--out", "O"], 2, "--gamma: 'nan': must be a finite number > 0"),
    (["fit", "SCENE", "--method", "gd", "--gamma", "-1", "--out", "O"], 2, "--gamma: '-1': must be a finite number > 0"),
    (["fit", "SCENE", "--seed", "-1", "--out", "O"], 2, "--seed: '-1': must be a whole number ≥ 0"),
    (["fit", "SCENE", "--method", "gd", "--max-iter", "0", "--out", "O"], 2, "--max-iter: '0': must be"),
    (["fit", "SCENE", "--workers", "0", "--out", "O"], 2, "--workers: '0': must be"),
    (["render", "SCENE", "--set", "building.width=1e308", "--out", "O"], 1,
     "--set building.width=1e+308 lies outside its bounds [6, 14]"),
    (["render", "SCENE", "--set", "building.width=100", "--out", "O"], 1,  # where to widen them: the scene's file
     "hint: widen building.width.min / building.width.max in " + str(DATASETS / "three_blocks" / "init.properties")
     + " (the scene's properties)"),
    (["serve", "--port", "-1"], 2, "--port: '-1': must be a whole number ≥ 0 and ≤ 65535"),
    (["serve", "--port", "99999"], 2, "--port: '99999'"),
    (["serve", "--host", "203.0.113.5", "--port", "0"], 1, "203.0.113.5 is not an address of this machine"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "CAM", "--shift", "nan", "--out", "O"], 2, "--shift: 'nan'"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "CAM", "--morph", "-1", "--out", "O"], 2, "--morph: '-1'"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "CAM", "--blur", "nan", "--out", "O"], 2, "--blur: 'nan'"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "CAM", "--blur", "1e9", "--out", "O"], 1,
     "blur_sigma 1e+09 is outside [0, 18]"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "LATIN1", "--out", "O"], 1, "latin1.toml: not UTF-8 text"),
    (["render", "NUL", "--out", "O"], 1, "the scene path contains a NUL byte"),
    (["classify", "IMG", "--scribbles", "IMG", "--labels", ",".join(f"l{k}" for k in range(300)), "--out", "O"], 1,
     "--labels names 300 labels; at most 254"),
])  # fmt: skip
def test_odd_command_line_values_get_a_one_line_error(tmp_path, capsys, argv, code, message):
    from conftest import GRAMMARS

    (tmp_path / "cam.toml").write_text("[camera]\nwidth = 96\nheight = 72\neye = [20.0, 8.0, 22.0]\n"
                                       "target = [5.0, 2.0, 4.0]\n")  # fmt: skip
    (tmp_path / "latin1.toml").write_bytes("# caméra\n".encode("latin-1"))
    subs = {"SCENE": DATASETS / "three_blocks", "O": tmp_path / "o", "HOUSE": GRAMMARS / "house.psml",
            "TRUTH": GRAMMARS / "house.properties", "CAM": tmp_path / "cam.toml", "LATIN1": tmp_path / "latin1.toml",
            "NUL": "scene\x00.toml", "IMG": DATASETS / "three_blocks" / "input.png"}  # fmt: skip
    rc, err = _cli([subs.get(a, a) for a in argv], capsys)
    assert (rc, "Traceback" in err) == (code, False), err
    assert message in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text, message", [
    ("b.w = 1e308\n", "b.w: bounds [5e+307, inf] are beyond ±1e12"),
    ("b.w = 1\nb.w.min = -1e308\nb.w.max = 1e308\n", "b.w: bounds [-1e+308, 1e+308] are beyond ±1e12"),
])  # fmt: skip
def test_parameter_bounds_must_be_finite_and_sane(text, message):
    props = parse_properties(text, "p.properties")
    with pytest.raises(PSMLError) as info:
        make_parameter("b.w", props.number("b.w"), props)
    assert info.value.message == message and info.value.line == 1


def test_huge_positions_and_long_symbols_are_positioned_errors():
    with pytest.raises(PSMLError, match=r"t\(\) offset \[1e\+308, 0.0, 0.0\] is beyond ±1e\+12"):
        derive("Axiom::t(1e308, 0, 0){a};")
    long = "w" * 70
    with pytest.raises(PSMLError, match="longer than 64 characters"):
        derive(f"Axiom::{{{long}}};")
    from workbench.camera import camera_from_dict

    with pytest.raises(PSMLError, match="zfar"):
        camera_from_dict({"width": 10, "height": 10, "eye": [0, 0, 5], "target": [0, 0, 0], "zfar": 1e308})


def test_names_from_the_page_keep_their_letters_and_lose_their_markup():
    """`shown` quotes a name inside markdown backticks: any script's letters and digits stay
    (Export showed `dé/ü` as `d_/_`), markup, control, bidirectional-override and combining
    characters and an undecodable byte's surrogate do not."""
    from workbench.viewer.inputs import shown

    assert shown("dé/ü 東京-2") == "dé/ü 東京-2"
    assert shown("a`b\u202eX*[y](z)") == "a_b_X__y_(z)"
    assert shown("caf\udce9") == "caf_" and shown("e\u0301") == "e_"
    assert shown("x" * 130) == "x" * 120 + "…"
