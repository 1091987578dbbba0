"""Names from input never become paths outside where they belong; files are read with limits;
results are written as one consistent set with the user's umask."""

import json
import os
import stat

import pytest
from conftest import DATASETS, GRAMMARS, run_cli, scene_copy
from psml_util import program

from workbench.cli import main
from workbench.io import MANIFEST, result_set, write_text_atomic
from workbench.psml import Grammar, PSMLError, load_grammar
from workbench.scene import load_scene


def _tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_a_scene_label_that_is_a_path_never_reaches_the_disk(tmp_path, capsys):
    d = scene_copy(tmp_path)
    victim = tmp_path / "victim" / "input.png"
    victim.parent.mkdir()
    victim.write_bytes(b"precious")
    toml = (d / "scene.toml").read_text()
    (d / "scene.toml").write_text(toml.replace('east = "likelihood/east.png"',
                                               '"../../victim/input" = "likelihood/east.png"'))  # fmt: skip
    before = _tree(tmp_path)
    assert main(["render", str(d), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {d / 'scene.toml'}: [likelihoods] label '../../victim/input' is not an identifier")
    assert victim.read_bytes() == b"precious" and _tree(tmp_path) == before


def test_a_psml_label_that_is_a_path_is_a_positioned_error():
    rules = 'Axiom::label("../../x"){j3d.terminal};'
    with pytest.raises(PSMLError) as info:
        Grammar(program(rules), "l.psml").derive()
    e = info.value
    assert "label '../../x' is not an identifier" in e.message
    line = program(rules).splitlines()[e.line - 1]
    assert line[e.column - 1 :].startswith('"../../x"')
    for ok in ("wall", "window_2", "roof.top", "a-b"):
        assert Grammar(program(f'Axiom::label("{ok}"){{j3d.terminal}};'), "l.psml").derive().labels == (ok,)


def test_classify_labels_option_refuses_paths(tmp_path, capsys):
    img = DATASETS / "three_blocks" / "input.png"
    rc = main(["classify", str(img), "--scribbles", str(img), "--labels", "a,../../x", "--out", str(tmp_path / "o")])
    assert rc == 1
    assert "--labels: label '../../x' is not an identifier" in capsys.readouterr().err
    assert main(["classify", str(img), "--scribbles", str(img), "--labels", "Wall,wall",
                 "--out", str(tmp_path / "o")]) == 1  # fmt: skip
    assert "names a label twice" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path.parent / "x.png").exists()


@pytest.mark.parametrize("path, message", [
    ("../../../../etc/passwd", "properties path '../../../../etc/passwd' leaves the grammar's folder"),
    ("/etc/passwd", "properties path '/etc/passwd' is absolute"),
    ("sub/../../outside.properties", "leaves the grammar's folder"),
    ("link.properties", "properties path 'link.properties' leaves the grammar's folder"),
    # any other text file beside the grammar (the page's editor could name one: red team, 2026-12-21)
    ("notes.txt", "useattributes() reads .properties files, not 'notes.txt'"),
    ("sub/.credentials", "useattributes() reads .properties files, not 'sub/.credentials'"),
    ("sub/.properties", "useattributes() reads .properties files, not 'sub/.properties'"),
])  # fmt: skip
def test_useattributes_stays_inside_the_grammars_folder_and_never_quotes_a_file(tmp_path, path, message):
    gdir = tmp_path / "g"
    gdir.mkdir()
    secret = tmp_path / "outside.properties"
    secret.write_text("root:x:0:0:secret = hunter2\n")
    (gdir / "link.properties").symlink_to(secret)
    (gdir / "sub").mkdir()
    for inside in (gdir / "notes.txt", gdir / "sub" / ".credentials", gdir / "sub" / ".properties"):
        inside.write_text("w = 4\nsecret = hunter2\n")  # readable as properties: only the name refuses it
    (gdir / "t.psml").write_text(program(f'Axiom::useattributes("{path}", "") s(@w, 1, 1){{a}};'))
    with pytest.raises(PSMLError) as info:
        load_grammar(gdir / "t.psml").derive()
    text = str(info.value)
    assert message in info.value.message and info.value.line == 5
    assert "root:x" not in text and "hunter2" not in text and "secret" not in text


def test_a_scenes_own_folder_may_hold_attribute_files(tmp_path):
    gdir, sdir = tmp_path / "g", tmp_path / "scene"
    gdir.mkdir()
    d = scene_copy(tmp_path)
    d.rename(sdir)
    (sdir / "extra.properties").write_text("building.tall = 6.5\n")
    text = (GRAMMARS / "building_mass.psml").read_text().replace('"building.properties"', '"../scene/extra.properties"')
    text = text.replace("@width, @height,", "@width, @tall,")
    (gdir / "b.psml").write_text(text)
    toml = (sdir / "scene.toml").read_text()
    (sdir / "scene.toml").write_text(toml.replace(str(GRAMMARS / "building_mass.psml"), str(gdir / "b.psml")))
    scene = load_scene(sdir)  # the scene's folder is a root: allowed
    assert scene.parameters["building.tall"].value == 6.5
    with pytest.raises(PSMLError, match="leaves the grammar's folder"):
        load_grammar(gdir / "b.psml").derive()  # alone, the grammar may not reach it


@pytest.fixture()
def odd_files(tmp_path):
    """A FIFO, a folder and files just past the size limits (sparse: no disk is used)."""
    os.mkfifo(tmp_path / "fifo.psml")
    for name, size in (("big.psml", (1 << 20) + 1), ("big.png", (64 << 20) + 1)):
        with open(tmp_path / name, "wb") as f:
            f.truncate(size)
    return tmp_path


@pytest.mark.parametrize("argv, message", [
    (["check", "/dev/zero"], "/dev/zero: grammar path is a FIFO, device or socket, not a regular file"),
    (["check", "DIR/fifo.psml"], "fifo.psml: grammar path is a FIFO, device or socket, not a regular file"),
    (["check", "DIR/big.psml"], "big.psml: grammar file is larger than 1 MiB"),
    (["check", str(GRAMMARS / "facade.psml"), "--properties", "DIR/big.psml"],
     "big.psml: properties file is larger than 1 MiB"),
    (["render", "DIR/fifo.psml", "--out", "DIR/o"], "fifo.psml: scene path is a FIFO, device or socket"),
    (["synth", str(GRAMMARS / "house.psml"), "--truth", str(GRAMMARS / "house.properties"), "--camera",
      "DIR/fifo.psml", "--out", "DIR/o"], "fifo.psml: camera path is a FIFO, device or socket"),
    (["check", str(GRAMMARS)], "grammar path is a folder, not a regular file"),
])  # fmt: skip
def test_endless_or_wrong_files_are_refused_with_their_name(argv, message, odd_files, capsys):
    argv = [a.replace("DIR", str(odd_files)) for a in argv]
    assert main(argv) == 1  # and at once: a FIFO is never opened for a blocking read
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and not (odd_files / "o").exists()


def test_endless_or_oversized_images_in_a_scene_are_refused(tmp_path, odd_files, capsys):
    d = scene_copy(tmp_path)
    toml = (d / "scene.toml").read_text()
    for old, new, message in (
        ('image = "input.png"', 'image = "/dev/zero"', "/dev/zero: image path is a FIFO, device or socket"),
        ('image = "input.png"', f'image = "{odd_files / "big.png"}"', "big.png: image file is larger than 64 MiB"),
        ('"likelihood/east.png"', f'"{odd_files / "fifo.psml"}"', "fifo.psml: likelihood image path is a FIFO"),
        ('"likelihood/east.png"', f'"{odd_files / "big.png"}"', "big.png: likelihood image file is larger than 64 MiB"),
    ):  # fmt: skip
        (d / "scene.toml").write_text(toml.replace(old, new))
        assert main(["render", str(d), "--out", str(tmp_path / "o")]) == 1
        assert message in capsys.readouterr().err


def _fit(scene, out, *extra):
    return main(["fit", str(scene), "--method", "gd", "--max-iter", "1", "--quiet", "--out", str(out), *extra])


def test_a_plain_fit_after_a_fit_view_run_leaves_no_stale_camera(tmp_path):
    out = tmp_path / "fit"
    assert _fit(DATASETS / "three_blocks", out, "--fit-view", "yaw") == 0
    assert (out / "camera.toml").is_file() and "view" in json.loads((out / "result.json").read_text())
    assert _fit(DATASETS / "three_blocks", out) == 0
    files = _tree(out)
    assert "camera.toml" not in files and "view" not in json.loads((out / "result.json").read_text())
    assert set(json.loads((out / MANIFEST).read_text())["files"]) == set(files) - {MANIFEST}
    assert [p.name for p in tmp_path.iterdir()] == ["fit"]  # no staging folders left behind


def test_an_interrupted_write_leaves_the_earlier_set_whole(tmp_path):
    out = tmp_path / "set"
    with result_set(out) as stage:
        write_text_atomic(stage / "result.json", "old")
        write_text_atomic(stage / "params.properties", "old")
    with pytest.raises(KeyboardInterrupt), result_set(out) as stage:
        write_text_atomic(stage / "params.properties", "new")
        raise KeyboardInterrupt  # Ctrl-C between two files
    assert (out / "result.json").read_text() == "old" and (out / "params.properties").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_a_folder_with_the_users_own_files_keeps_them(tmp_path):
    out = tmp_path / "likelihood"
    out.mkdir()
    (out / "sky.png").write_bytes(b"painted by hand")
    with result_set(out) as stage:
        write_text_atomic(stage / "a.png", "1")
        write_text_atomic(stage / "b.png", "1")
    with result_set(out) as stage:
        write_text_atomic(stage / "a.png", "2")
    assert _tree(out) == [MANIFEST, "a.png", "sky.png"]  # b.png was the earlier set's: removed
    assert (out / "sky.png").read_bytes() == b"painted by hand" and (out / "a.png").read_text() == "2"
    (tmp_path / "file").write_text("x")
    with pytest.raises(PSMLError, match="the output path is a file"), result_set(tmp_path / "file"):
        pass


def test_outputs_get_the_users_umask(tmp_path):
    out = tmp_path / "r"
    rc, _, err = run_cli("render", DATASETS / "three_blocks", "--out", out, preexec_fn=lambda: os.umask(0o027))
    assert rc == 0, err
    modes = {p.relative_to(out).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in [out, *out.rglob("*")]}
    assert modes["."] == 0o750
    assert modes["masks"] == 0o750 and modes["labels.png"] == 0o640 and modes["masks/east.png"] == 0o640
