"""What a red-team pass over the command line found (2026-12-21), each shown fixed: a scene that
asks for more memory than the machine has, a classifier file that would run code, TOML nested
past Python's recursion limit, output paths that fail only after the work is done, a scene path
that is not UTF-8, and camera files that made `synth` write a scene it cannot read."""

import json
import os
import subprocess
import sys

import joblib
import numpy as np
import pytest
from conftest import DATASETS, GRAMMARS, scene_copy

from workbench.cli import main
from workbench.scene import load_scene


def _err(argv, capsys) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err


def test_a_scene_whose_cost_volume_would_not_fit_is_refused_before_any_image_is_read(tmp_path, capsys):
    d = scene_copy(tmp_path)
    toml = (d / "scene.toml").read_text().replace("width = 640", "width = 8192").replace("height = 480", "height = 8192")
    (d / "scene.toml").write_text(toml)
    (d / "input.png").unlink()  # the photo is optional; the likelihoods are what would fill memory
    toml = "\n".join(ln for ln in toml.splitlines() if not ln.startswith("image ="))
    (d / "scene.toml").write_text(toml)
    rc, err = _err(["render", d, "--out", tmp_path / "o"], capsys)
    # 4 labels (background, north, south, east) × 8192² = 268,435,456 values
    assert rc == 1 and "4 likelihood images of 8192×8192 make a cost volume of 268,435,456 values, more than " \
                       "the 134,217,728 allowed" in err, err  # fmt: skip
    assert "use a smaller camera" in err and not (tmp_path / "o").exists()


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"echo ran > {self.marker}",))


def test_a_classifier_file_that_names_another_function_is_refused_before_it_runs(tmp_path, capsys):
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.joblib"
    joblib.dump({"format": "workbench-classifier", "version": 2, "classifier": _Payload(marker)}, evil)
    photo = tmp_path / "photo.png"
    photo.write_bytes((DATASETS / "facade" / "input.png").read_bytes())
    rc, err = _err(["parse", photo, "--grammar", GRAMMARS / "artdeco.psml", "--classifier", evil, "--quick",
                    "--out", tmp_path / "o"], capsys)  # fmt: skip
    assert rc == 1 and f"{evil}: not a classifier written by `workbench classify --save`: it refers to " \
                       "posix.system" in err, err  # fmt: skip
    assert not marker.exists() and not (tmp_path / "o").exists()


def test_a_classifier_file_with_an_array_of_python_objects_is_refused(tmp_path):
    # joblib reads such arrays with a second unpickler of its own: they must not get that far
    from workbench.parse import read_classifier

    path = tmp_path / "objects.joblib"
    marker = tmp_path / "ran"
    joblib.dump({"format": "workbench-classifier", "version": 2,
                 "classifier": np.array([_Payload(marker), "x"], dtype=object)}, path)  # fmt: skip
    with pytest.raises(ValueError, match=r"objects.joblib: not a classifier written by `workbench classify --save`: "
                                         r"it refers to (an array of Python objects|posix.system)"):  # fmt: skip
        read_classifier(path)
    joblib.dump({"format": "workbench-classifier", "version": 2, "classifier": np.array(["a", 1], dtype=object)},
                path)  # fmt: skip
    with pytest.raises(ValueError, match=r"it refers to an array of Python objects"):
        read_classifier(path)
    assert not marker.exists()


def test_every_kind_of_stored_classifier_still_loads(tmp_path):
    from workbench.classify import make_classifier
    from workbench.parse import read_classifier, save_classifier

    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (30, 40, 3)).astype(np.uint8)
    target = rng.integers(-1, 3, (30, 40))
    for kind in ("forest", "gmm"):
        clf = make_classifier(kind, ("background", "a", "b")).fit([img], [target])
        back, _ = read_classifier(save_classifier(clf, tmp_path / f"{kind}.joblib"))
        assert type(back) is type(clf)
        np.testing.assert_array_equal(back.predict_proba(img), clf.predict_proba(img))
    # an auto-context chain with a learned guided stage after it (what `classify --dataset` stores)
    from workbench.autocontext import AutoContextForest
    from workbench.guided import GuidedForest
    from workbench.parse import read_stored

    imgs, targets = [img, img[::-1].copy()], [target, target[::-1].copy()]
    chain = AutoContextForest(("background", "a", "b"), folds=2, per_class=50, n_estimators=3, stages=2)
    held = chain.fit_held_out(imgs, targets)
    maps = [np.clip(t, 0, 2).astype(np.uint8) for t in targets]
    stage = GuidedForest(chain.labels, per_class=50, n_estimators=3, grammar="g.psml", grammar_sha256="ab")
    stage.fit(imgs, targets, held, maps, chain.chain[0].features)
    back = read_stored(save_classifier(chain, tmp_path / "chain.joblib", {"facades": [1]}, stage))
    assert back.about == {"facades": [1]} and back.guided.grammar == "g.psml"
    f1 = chain.chain[0].features(img)
    p = chain.predict_proba(img, features=f1)
    np.testing.assert_array_equal(back.guided.predict(f1, p, maps[0]), stage.predict(f1, p, maps[0]))
    # a guided stage beside a classifier it was not trained after is refused, not used
    save_classifier(clf, tmp_path / "odd.joblib", guided=stage)
    with pytest.raises(ValueError, match=r"odd.joblib: its guided stage does not belong to its classifier"):
        read_stored(tmp_path / "odd.joblib")
    for odd in (GuidedForest(chain.labels), GuidedForest(3, forest=stage.forest)):  # untrained; labels no tuple
        save_classifier(chain, tmp_path / "odd.joblib", guided=odd)
        with pytest.raises(ValueError, match=r"odd.joblib: its guided stage does not belong to its classifier"):
            read_stored(tmp_path / "odd.joblib")
    assert joblib.load(save_classifier(clf, tmp_path / "plain.joblib"))["version"] == 2  # no stage: as before


def test_toml_nested_past_the_recursion_limit_is_one_line(tmp_path, capsys):
    d = scene_copy(tmp_path)
    with open(d / "scene.toml", "a") as f:
        f.write("\ndeep = " + "[" * 5000 + "]" * 5000 + "\n")
    rc, err = _err(["render", d, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and f"{d / 'scene.toml'}: arrays or tables nested too deeply" in err, err


def test_an_output_path_that_cannot_be_a_folder_is_refused_before_the_work(tmp_path, capsys):
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "afile").write_text("x")
    import time

    for out, message in ((tmp_path / "dangling", "the output path is a symbolic link to nothing"),
                         (tmp_path / "afile" / "sub", f"{tmp_path / 'afile'} is a file, so no folder can be made")):
        t = time.perf_counter()
        rc, err = _err(["fit", DATASETS / "facade", "--out", out], capsys)  # a fit of seconds, not begun
        assert rc == 1 and message in err, err
        assert time.perf_counter() - t < 5.0  # refused before the scene loads; the fit alone takes 8 s or more
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "dangling"]  # no stage left behind


def test_a_scene_path_that_is_not_utf8_still_gets_its_results(tmp_path):
    src = scene_copy(tmp_path)
    odd = os.fsencode(tmp_path) + b"/sc\xff"
    os.rename(src, odd)
    out = tmp_path / "o"
    p = subprocess.run([sys.executable, "-m", "workbench.cli", "fit", odd, "--method", "gd", "--max-iter", "1",
                        "--out", str(out)], capture_output=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr.decode(errors="replace")
    header = (out / "params.properties").read_text(encoding="utf-8").splitlines()[1]
    assert header.endswith("sc\\udcff/scene.toml"), header  # the byte shown, the file still UTF-8


def test_synth_writes_camera_strings_as_toml_and_refuses_a_name_that_is_not_one(tmp_path, capsys):
    cam = tmp_path / "cam.toml"
    cam.write_text('[camera]\nwidth = 96\nheight = 72\neye = [20.0, 8.0, 22.0]\ntarget = [5.0, 2.0, 4.0]\n'
                   'note = "made by bob\\nwho = \\"x\\""\n')  # fmt: skip
    base = ["synth", GRAMMARS / "house.psml", "--truth", GRAMMARS / "house.properties", "--camera", cam]
    rc, err = _err([*base, "--blob-radius", "1e300", "--out", tmp_path / "s"], capsys)  # a blob over everything
    assert rc == 0, err
    sc = load_scene(tmp_path / "s")
    assert (sc.camera.width, sc.camera.height) == (96, 72)
    assert 'note = "made by bob\\nwho = \\"x\\""' in (tmp_path / "s" / "scene.toml").read_text()
    (tmp_path / "v.toml").write_text('name = 5\n[camera]\nwidth = 96\nheight = 72\neye = [20.0, 8.0, 22.0]\n'
                                     'target = [5.0, 2.0, 4.0]\n')  # fmt: skip
    base[-1] = tmp_path / "v.toml"
    rc, err = _err([*base, "--out", tmp_path / "s2"], capsys)
    assert rc == 1 and "v.toml: the view's name must be a string, not 5" in err, err
    (tmp_path / "noh.toml").write_text('[camera]\nwidth = 96\neye = [20.0, 8.0, 22.0]\ntarget = [5.0, 2.0, 4.0]\n')
    base[-1] = tmp_path / "noh.toml"
    rc, err = _err([*base, "--out", tmp_path / "s3"], capsys)  # the camera file is named, not the scene to be made
    assert rc == 1 and err.strip() == f"error: {tmp_path / 'noh.toml'}: [camera] needs 'height'", err
    assert not (tmp_path / "s3").exists()


@pytest.mark.parametrize("argv, code, message", [
    (["fit", "SCENE", "--seed", "2147483648", "--out", "O"], 2, "--seed: '2147483648': must be a whole number ≥ 0 "
                                                                 "and ≤ 2147483647"),
    (["fit", "SCENE", "--workers", "1000", "--out", "O"], 2, "--workers: '1000': must be a whole number ≥ 1 and ≤ 256"),
    (["synth", "HOUSE", "--truth", "TRUTH", "--camera", "CAM", "--blobs", "1000000000", "--out", "O"], 2,
     "--blobs: '1000000000'"),
    (["classify", "--dataset", "O", "--facades", "1-3000000000", "--save", "O/x.joblib"], 1,
     "--facades '1-3000000000': 1-3000000000 is not a range of facade numbers 1–9999, low to high"),
    (["classify", "--dataset", "O", "--facades", "9-3", "--save", "O/x.joblib"], 1, "9-3 is not a range"),
    (["fit", "HOUSE", "--out", "O"], 1, "house.psml: this is a psml file, not a scene"),  # a grammar for a scene
    (["fit", "TYPO", "--out", "O"], 1, "facde: scene file not found\n  hint: pass a scene.toml or a folder holding "
                                        "one; did you mean "),  # the scene folder beside it, by name
    (["derive", "HOUSE", "--out", "XYZ"], 1, "o/house.xyz: unsupported model format '.xyz': name it "
                                                   ".glb, .gltf, .obj, .ply or .stl"),  # the path, not the suffix alone
    # a misspelt option is the sub-command's mistake, said with its usage and the option meant
    (["fit", "SCENE", "--metod", "gd", "--out", "O"], 2, "usage: workbench fit "),
    (["fit", "SCENE", "--metod", "gd", "--out", "O"], 2, "workbench fit: error: unrecognized arguments: --metod gd "
                                                        "(did you mean --method?)"),
    (["bench", "artdeco", "--quikc"], 2, "workbench bench artdeco: error: unrecognized arguments: --quikc (did you "
                                         "mean --quick?)"),  # a sub-command's own sub-command
    (["--bogus", "fit", "SCENE", "--out", "O"], 2, "workbench: error: unrecognized arguments: --bogus\n"),  # before it
    (["fit", "SCENE", "--method", "gd", "--supersample", "9", "--out", "O"], 2,
     "argument --supersample: '9': must be a whole number ≥ 1 and ≤ 8"),
    (["fit", "SCENE", "--supersample", "2", "--out", "O"], 1, "--supersample applies to --method gd or lbfgs only"),
    (["fit", "SCENE", "--method", "gd", "--gradient", "fd", "--supersample", "2", "--out", "O"], 1,
     "--supersample applies to the exact gradient, not to --gradient fd"),
])  # fmt: skip
def test_command_line_numbers_past_what_the_machine_can_do_are_refused(tmp_path, capsys, argv, code, message):
    subs = {"SCENE": DATASETS / "three_blocks", "O": tmp_path / "o", "HOUSE": GRAMMARS / "house.psml",
            "TRUTH": GRAMMARS / "house.properties", "CAM": tmp_path / "cam.toml",
            "XYZ": tmp_path / "o" / "house.xyz", "TYPO": DATASETS / "facde"}  # fmt: skip
    try:
        rc = main([str(subs.get(a, a)) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err
    assert (rc, "Traceback" in err) == (code, False) and message in err, err
    if "TYPO" in argv:
        assert err.rstrip().endswith(f"did you mean {DATASETS / 'facade'}?"), err


def test_a_usage_error_is_said_on_the_first_line_then_the_usage(tmp_path, capsys):
    """A new user's find: argparse put the six-line usage of ``fit`` before its one-line error."""
    with pytest.raises(SystemExit) as e:
        main(["fit", str(DATASETS / "three_blocks"), "--method", "gd", "--max-iter", "x", "--out", str(tmp_path / "o")])
    lines = capsys.readouterr().err.splitlines()
    assert e.value.code == 2 and lines[0] == "workbench fit: error: argument --max-iter: 'x' is not a whole number"
    assert lines[1].startswith("usage: workbench fit [-h]") and lines[-1] == "(`workbench fit --help` explains every option)"


@pytest.mark.parametrize("command", ["fit", "fit-many"])
def test_an_option_that_does_not_apply_is_said_before_its_value_is_read(tmp_path, capsys, command):
    """A new user's find: `--max-iter x` with the default method said 'x is not a whole number';
    the user fixed it only to learn that --max-iter does not apply to robust."""
    out = str(tmp_path / "o")
    assert main([command, str(DATASETS / "three_blocks"), "--max-iter", "x", "--out", out]) == 1
    assert capsys.readouterr().err.strip() == "error: <command line>: --max-iter applies to --method gd or lbfgs only"
    more = ["--supersample", "2"] if command == "fit" else []  # fit-many has no --supersample
    assert main([command, str(DATASETS / "three_blocks"), "--method", "lbfgs", "--max-iter", "2", "--out", out,
                 "--quiet", *more]) == 0  # fmt: skip
    if command == "fit":  # the option reached the search, and the files say what it descended
        assert json.loads((tmp_path / "o" / "result.json").read_text())["supersample"] == 2
        assert (tmp_path / "o" / "energy.csv").read_text().startswith("iteration,energy_supersample2,evaluations,")
    else:
        assert (tmp_path / "o" / "summary.json").is_file()


def test_a_misspelt_properties_key_is_a_warning_at_its_line(tmp_path, capsys):
    layer = tmp_path / "typo.properties"
    layer.write_text("# my guess\nbuilding.width = 9\nbuilding.widht = 12\nbuilding.westwidht.max = 9\n")
    rc = main(["check", str(GRAMMARS / "building_mass.psml"), "--properties", str(layer)])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"{layer}:3:" in out and "'building.widht' is no parameter this grammar reads, so it changes " \
                                    "nothing (did you mean building.width?)" in out, out  # fmt: skip
    assert f"{layer}:4:" in out and "did you mean building.westwidth?" in out
    assert "'building.width'" not in out  # a real parameter is no warning


def test_a_file_that_is_no_image_says_so_without_python_internals(tmp_path, capsys):
    d = scene_copy(tmp_path)
    (d / "likelihood" / "east.png").write_bytes(b"not an image at all")
    rc, err = _err(["render", d, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and f"{d / 'likelihood' / 'east.png'}: not an image this reads" in err, err
    assert "BytesIO" not in err


def test_serve_refuses_a_missing_scene_or_root_before_any_server_starts(tmp_path):
    from conftest import free_port, run_cli

    for argv, message in ((["serve", tmp_path / "nosuch"], f"{tmp_path / 'nosuch'}: scene file not found"),
                          (["serve", "--root", tmp_path / "nowhere"], f"{tmp_path / 'nowhere'}: the root folder does "
                                                                      "not exist")):  # fmt: skip
        rc, out, err = run_cli(*argv, "--port", free_port())
        assert rc == 1 and message in err, err
        assert "http" not in (out + err).lower() and "Traceback" not in err  # no banner of a server that is not up
    assert not (tmp_path / "nowhere").exists()


def test_parse_says_what_is_wrong_with_the_files_it_is_given(tmp_path, capsys):
    photo = DATASETS / "facade" / "input.png"
    (tmp_path / "fake.joblib").write_text("# not a pickle\n")
    (tmp_path / "notes.txt").write_text("hello\n")
    from PIL import Image

    Image.new("RGBA", (40, 30)).save(tmp_path / "small.png")
    base = ["parse", photo, "--grammar", GRAMMARS / "artdeco.psml", "--quick", "--out", tmp_path / "o"]
    for argv, message in (
        ([*base[:1], tmp_path, *base[2:]], f"{tmp_path}: a folder, not a photo"),
        ([*base, "--classifier", tmp_path / "notes.txt"], f"{tmp_path / 'notes.txt'}: not a .joblib file"),
        ([*base, "--classifier", tmp_path / "fake.joblib"],
         f"{tmp_path / 'fake.joblib'}: not a classifier file written by `workbench classify --save` (it does not "
         "read as one"),
        ([*base, "--scribbles", tmp_path / "small.png"],  # both files named, with their sizes (640×480: the photo's)
         f"{tmp_path / 'small.png'}: the scribbles are 40×30, the photo {photo} is 640×480: paint them on that photo"),
    ):  # fmt: skip
        rc, err = _err(argv, capsys)
        assert rc == 1 and message in err, err
    assert not (tmp_path / "o").exists()


def test_classify_dataset_with_forest_trains_a_forest(tmp_path, capsys):
    from test_learning import FIXTURES

    from workbench.autocontext import AutoContextForest
    from workbench.classify import ForestClassifier
    from workbench.parse import read_stored

    # auto-context (the default) without its guided stage: no grammar fits (test_learning trains one)
    for kind, cls in (("forest", ForestClassifier), (None, AutoContextForest)):
        path = tmp_path / f"{kind}.joblib"
        argv = ["classify", "--dataset", FIXTURES, "--facades", "1-2", "--save", path]
        rc, err = _err([*argv, "--classifier", kind] if kind else [*argv, "--no-guided"], capsys)
        assert rc == 0, err
        stored = read_stored(path)
        assert type(stored.classifier) is cls and stored.about["classifier"] == (kind or "autocontext")
        assert stored.guided is None


def test_a_reader_that_stops_early_is_no_error():
    # 270 KB of JSON outgrows the pipe's 64 KiB, so the writer is still writing when `head` stops
    argv = ["derive", str(GRAMMARS / "artdeco.psml"), "--set", "bays=10", "--set", "floors=8"]
    p = subprocess.Popen([sys.executable, "-m", "workbench.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout.read(10) == b'{\n  "param'
    p.stdout.close()
    whole = subprocess.run([sys.executable, "-m", "workbench.cli", *argv], capture_output=True).stdout
    assert len(whole) > 4 * 65536  # more than the pipe holds: the writer was still writing
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 0 and err == "", err


def test_ctrl_c_stops_a_fit_at_its_next_iteration_and_writes_it(tmp_path, capsys):
    import _thread
    import signal
    import threading

    out = tmp_path / "o"
    # a background job's SIGINT may be ignored (CI's shell), and interrupt_main then does nothing
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(2.0, _thread.interrupt_main)  # Ctrl-C, 2 s into a fit of 8 s or more
    timer.start()
    try:
        rc = main(["fit", str(DATASETS / "facade"), "--out", str(out)])
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
    err = capsys.readouterr().err
    doc = json.loads((out / "result.json").read_text())
    assert rc == 130 and err.startswith(f"stopped by Ctrl-C after {doc['iterations']} iterations: Energy "), err
    assert f"the fit so far → {out}" in err and "Traceback" not in err
    assert doc["stopped"] is True and doc["method"] == "robust" and doc["energy"] <= doc["initial_energy"]
    assert (out / "params.properties").is_file()


def test_a_second_ctrl_c_aborts():
    import signal

    from workbench.commands import CtrlCStops

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with CtrlCStops() as ctrl_c:
            assert not ctrl_c.is_set()
            signal.raise_signal(signal.SIGINT)  # the first: a request, no exception
            assert ctrl_c.is_set()
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
        with pytest.raises(KeyboardInterrupt):  # and Ctrl-C is Ctrl-C again
            signal.raise_signal(signal.SIGINT)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with CtrlCStops() as ctrl_c:  # a job that ignores SIGINT keeps ignoring it
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_photo_whose_frame_the_grammar_cannot_hold_says_which_bound_and_why():
    from workbench.artdeco import grammar_for
    from workbench.psml import PSMLError

    with pytest.raises(PSMLError) as info:  # facade.psml bounds facade.width to [8, 20]
        grammar_for(420, 689, GRAMMARS / "facade.psml")
    e = info.value
    assert e.file == str(GRAMMARS / "facade.psml")
    assert e.message.startswith("a photo of 420×689 pixels sets the facade's frame to 6.096 × 10 (10 units high, as "
                                "wide as the photo's shape), which this grammar cannot take: facade.width = "), e.message
    assert "outside its own bounds [8, 20]" in e.message and "widen the bounds" in e.hint
    for w, h in ((420, 689), (765, 612), (1200, 800), (700, 600)):  # tall and wide photos (facade 9 is 765×612)
        width = grammar_for(w, h, GRAMMARS / "artdeco.psml").parameters["facade.width"].value
        assert width == pytest.approx(10 * w / h)


def test_a_photo_of_the_wrong_size_is_refused_from_its_header(tmp_path, capsys):
    from PIL import Image

    d = scene_copy(tmp_path)
    Image.new("RGB", (4000, 3000)).save(d / "input.png")  # 36 MB decoded, a few KB on disk
    rc, err = _err(["render", d, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and f"{d / 'input.png'}: image is 4000×3000; the scene's camera is 640×480" in err, err


def test_an_error_on_a_very_long_line_quotes_the_part_around_its_column():
    from workbench.psml import Grammar, PSMLError

    pad = " " * 5000
    text = f'grammar T {{ method main() {{ rules {{ Axiom::i("box", {{1, 1, 1}}){pad}{{a}} ; {pad}b ! c; }} }} }}'
    with pytest.raises(PSMLError) as info:
        Grammar(text, "long.psml").derive()
    e = info.value
    quoted, caret = str(e).splitlines()[1:3]
    # the line's last 160 characters (the caret is near its end): cut on the left only
    assert len(str(e)) < 600 and quoted.startswith("    …") and not quoted.endswith("…") and len(quoted) == 4 + 1 + 160
    assert quoted[len(caret) - 1] == text[e.column - 1] == "!"  # the caret still under the bad character


def test_a_repeat_past_the_limit_says_how_many_in_a_few_digits():
    from psml_util import program

    from workbench.psml import Grammar, PSMLError

    with pytest.raises(PSMLError) as info:
        Grammar(program('Axiom::i("box", {1, 1, 1}){a}; a::repeat("x", 1e-300){b}; b::{j3d.terminal};'),
                "r.psml").derive()  # fmt: skip
    assert "repeat would make 1e+300 tiles (limit " in info.value.message and len(info.value.message) < 80


@pytest.mark.parametrize("raw", ["1_0", "١٠", "0x10", "1e", "--1"])
def test_a_properties_number_is_plain_ascii_decimal(raw):
    from workbench.psml import PSMLError, parse_properties

    p = parse_properties(f"a = {raw}\nb = -1.5e+2\nc = .5\n", "n.properties")
    assert (p.number("b"), p.number("c")) == (-150.0, 0.5)
    with pytest.raises(PSMLError, match=r"value of 'a' is not a finite number"):
        p.number("a")


def test_ctrl_c_to_the_process_group_stops_a_fit_with_worker_processes_too(tmp_path):
    import signal
    import time

    out = tmp_path / "o"
    # Python's own SIGINT handler first: CI's background shell may hand the child SIGINT ignored
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from workbench.cli import main; sys.exit(main(sys.argv[1:]))")  # fmt: skip
    p = subprocess.Popen([sys.executable, "-c", code, "fit", str(DATASETS / "facade"), "--workers", "2", "--out",
                          str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)  # fmt: skip
    time.sleep(8)  # the workers are up (spawning takes 2-3 s) and evaluating
    os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C does: the parent and its workers
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "stopped by Ctrl-C after" in err and "Traceback" not in err, err
    assert json.loads((out / "result.json").read_text())["stopped"] is True


# -- a second pass (2026-12-21): outputs that are no regular file, late checks, photo sizes -------
def _derive(*extra, timeout=60):
    from conftest import run_cli

    return run_cli("derive", GRAMMARS / "house.psml", *extra, timeout=timeout)


def test_an_output_file_that_is_no_regular_file_is_refused_before_anything_is_written(tmp_path):
    import stat

    fifo, folder, fifo_link, dangling = (tmp_path / n for n in ("ff.json", "adir", "link.json", "dangling.json"))
    os.mkfifo(fifo)
    folder.mkdir()
    fifo_link.symlink_to(fifo)  # as a link to /proc/self/fd/1 was: replaced by a regular file
    dangling.symlink_to(tmp_path / "nowhere")
    (tmp_path / "afile").write_text("x")
    hint = "give --json the path of a file (a new name, or a regular file to replace)"
    for path, message in ((fifo, "the output path is a FIFO, not a regular file"),
                          (folder, "the output path is a folder, not a regular file"),
                          (fifo_link, "the output path is a symbolic link to a FIFO, not a regular file"),
                          (dangling, "the output path is a symbolic link to nothing"),
                          (tmp_path / "afile" / "d.json", f"{tmp_path / 'afile'} is a file, so no folder")):  # fmt: skip
        rc, out, err = _derive("--json", path)
        assert rc == 1 and err.startswith(f"error: {path}: {message}") and hint in err, err
        assert ".tmp" not in err and "Traceback" not in err and out == ""
    os.mkfifo(tmp_path / "m.glb")
    rc, out, err = _derive("--json", tmp_path / "new.json", "--out", tmp_path / "m.glb")  # checked before the JSON
    assert rc == 1 and f"{tmp_path / 'm.glb'}: the output path is a FIFO" in err and "give --out" in err, err
    assert not (tmp_path / "new.json").exists()
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and stat.S_ISFIFO(os.stat(tmp_path / "m.glb").st_mode)
    assert folder.is_dir() and fifo_link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile", "dangling.json", "ff.json", "link.json",
                                                          "m.glb"]  # fmt: skip


def test_a_link_to_a_regular_file_is_written_through_and_kept(tmp_path):
    target, link = tmp_path / "real" / "doc.json", tmp_path / "doc.json"
    target.parent.mkdir()
    target.write_text("old")
    link.symlink_to(target)
    rc, _, err = _derive("--json", link)
    assert rc == 0, err
    assert link.is_symlink() and json.loads(target.read_text())["parameters"][0]["name"] == "house.width"
    assert sorted(p.name for p in target.parent.iterdir()) == ["doc.json"]  # no temporary file left


def test_every_atomic_writer_refuses_a_fifo(tmp_path):
    from workbench.io import write_json_atomic, write_text_atomic
    from workbench.psml import PSMLError

    os.mkfifo(tmp_path / "f")
    for write, value in ((write_text_atomic, "x"), (write_json_atomic, {"a": 1})):
        with pytest.raises(PSMLError, match="the output path is a FIFO, not a regular file"):
            write(tmp_path / "f", value)
    assert os.listdir(tmp_path) == ["f"]


def test_classify_save_is_checked_before_the_training(tmp_path, capsys):
    import time

    from PIL import Image

    photo, scribbles = tmp_path / "photo.png", tmp_path / "s.png"
    truth = np.zeros((120, 160), np.uint8)
    truth[:, 80:] = 1
    from conftest import scribbles_from

    Image.fromarray(np.zeros((120, 160, 3), np.uint8) + 90).save(photo)
    Image.fromarray(scribbles_from(truth, ("background", "wall"), step=5)).save(scribbles)
    (tmp_path / "d.joblib").mkdir()
    for save, message in ((tmp_path / "d.joblib", "the output path is a folder, not a regular file; give --save"),
                          (photo / "c.joblib", f"{photo} is a file, so no folder can be made under it")):  # fmt: skip
        t = time.perf_counter()
        rc, err = _err(["classify", photo, "--scribbles", scribbles, "--labels", "wall", "--save", save], capsys)
        assert rc == 1 and f"error: {save}: {message}" in err, err
        assert time.perf_counter() - t < 2.0  # before the features (≈ 9 s on a 1024² photo)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.joblib", "photo.png", "s.png"]


def test_bench_artdeco_checks_its_out_and_json_before_it_trains(tmp_path):
    import time

    from conftest import run_cli
    from test_learning import FIXTURES

    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    base = ["bench", "artdeco", "--data", FIXTURES, "--split", "train", "--limit", "1", "--quick"]
    for extra, message in ((["--json", tmp_path / "adir", "--out", tmp_path / "x"],
                            f"{tmp_path / 'adir'}: the output path is a folder"),
                           (["--out", tmp_path / "afile" / "o", "--json", tmp_path / "x.json"],
                            f"{tmp_path / 'afile'} is a file, so no folder")):  # fmt: skip
        t = time.perf_counter()
        rc, _, err = run_cli(*base, *extra, timeout=60)
        assert rc == 1 and message in err and "Traceback" not in err, err
        assert time.perf_counter() - t < 20  # the training alone takes minutes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


def test_a_photo_past_the_classifiers_pixel_limit_or_too_small_is_refused_from_its_header(tmp_path, capsys):
    import time

    from PIL import Image

    big, tiny = tmp_path / "big.png", tmp_path / "tiny.png"
    Image.new("RGB", (2049, 2048)).save(big)  # one column past 2048²: a PNG of a few KB
    Image.new("RGB", (1, 1)).save(tiny)
    os.mkfifo(tmp_path / "fifo.png")
    parse = ["--grammar", GRAMMARS / "artdeco_groups.psml", "--quick", "--out", tmp_path / "o"]
    for argv, message in (
        (["classify", big, "--scribbles", big, "--labels", "wall", "--out", tmp_path / "o"],
         f"{big}: the photo is 2049×2048 (4,196,352 pixels), more than the 4,194,304 (2048×2048) a classifier takes "
         "(its memory grows with the pixels): resize it"),
        (["parse", big, "--scribbles", big, *parse], f"{big}: the photo is 2049×2048 (4,196,352 pixels)"),
        (["parse", tiny, "--scribbles", tiny, *parse], f"{tiny}: the photo is 1×1 pixels; a facade photo needs at "
                                                       "least 32 on each side"),
        (["parse", tmp_path / "fifo.png", "--scribbles", tiny, *parse],
         f"{tmp_path / 'fifo.png'}: not a regular file (a FIFO, device or socket)"),
    ):  # fmt: skip
        t = time.perf_counter()
        rc, err = _err(argv, capsys)
        assert rc == 1 and f"error: {message}" in err, err
        assert time.perf_counter() - t < 5.0  # from the header: the 4 Mpx photo was 5.7 GB and a minute in parse
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("doc, why", [
    ({"format": "workbench-classifier", "version": 2}, "it holds no classifier"),
    ({"format": "workbench-classifier", "version": "2", "classifier": 1}, "its version is '2', not a whole number"),
    ({"format": "workbench-classifier", "version": True, "classifier": 1}, "its version is True, not a whole number"),
    ({"format": "workbench-classifier", "version": 2, "classifier": 1},
     "its classifier is of type int, not one of the workbench's"),
    ({"format": "workbench-classifier", "version": 2, "classifier": "forest"}, "its classifier is of type str"),
    ("autocontext", "its auto-context chain holds no trained forests"),
    ("forest", "its classifier is not a trained one"),
])  # fmt: skip
def test_a_crafted_classifier_file_is_one_line_naming_it(tmp_path, capsys, doc, why):
    from workbench import artdeco as A
    from workbench.autocontext import AutoContextForest
    from workbench.classify import ForestClassifier

    if doc == "autocontext":
        doc = {"format": "workbench-classifier", "version": 2, "classifier": AutoContextForest(A.LABELS)}
    elif doc == "forest":  # never trained: no forest inside
        doc = {"format": "workbench-classifier", "version": 2, "classifier": ForestClassifier(A.LABELS)}
    path = tmp_path / "x.joblib"
    joblib.dump(doc, path)
    rc, err = _err(["parse", DATASETS / "facade" / "input.png", "--grammar", GRAMMARS / "artdeco_groups.psml",
                    "--classifier", path, "--quick", "--out", tmp_path / "p"], capsys)  # fmt: skip
    assert rc == 1 and err == f"error: {path}: not a classifier written by `workbench classify --save` ({why}" + \
        err[err.index(why) + len(why):], err  # fmt: skip
    assert err.count("\n") == 1 and not (tmp_path / "p").exists()


def test_scribbles_that_mark_too_little_name_their_file(tmp_path, capsys):
    from PIL import Image

    photo, scribbles = tmp_path / "photo.png", tmp_path / "s.png"
    Image.new("RGB", (64, 48), (90, 90, 90)).save(photo)
    Image.new("RGBA", (64, 48), (255, 255, 255, 255)).save(scribbles)  # white: background strokes only
    for argv in (["classify", photo, "--scribbles", scribbles, "--labels", "wall", "--out", tmp_path / "o"],
                 ["parse", photo, "--scribbles", scribbles, "--grammar", GRAMMARS / "artdeco_groups.psml", "--quick",
                  "--out", tmp_path / "o"]):  # fmt: skip
        rc, err = _err(argv, capsys)
        assert rc == 1 and f"error: {scribbles}: scribbles must mark at least two labels (found background)" in err, err
    assert not (tmp_path / "o").exists()


def test_synth_refuses_a_view_name_its_scene_could_not_hold_naming_the_camera_file(tmp_path, capsys):
    cam = '[camera]\nwidth = 96\nheight = 72\neye = [20.0, 8.0, 22.0]\ntarget = [5.0, 2.0, 4.0]\n'
    for name in ("3cam", "front", "Front"):
        (tmp_path / f"{name}.toml").write_text(cam)
    base = ["synth", GRAMMARS / "house.psml", "--truth", GRAMMARS / "house.properties", "--out", tmp_path / "s"]
    rc, err = _err([*base, "--camera", tmp_path / "front.toml", "--camera", tmp_path / "3cam.toml"], capsys)
    assert rc == 1 and err.startswith(f"error: {tmp_path / '3cam.toml'}: the view's name '3cam' (the file's stem, or "
                                      "its name key) is not one a scene takes (letters, digits, _ or -, starting "
                                      "with a letter or _"), err  # fmt: skip
    rc, err = _err([*base, "--camera", tmp_path / "front.toml", "--camera", tmp_path / "Front.toml"], capsys)
    assert rc == 1 and f"error: {tmp_path / 'Front.toml'}: views need different, non-empty names: 'Front' is " \
                       f"{tmp_path / 'front.toml'}'s too" in err, err  # fmt: skip
    assert not (tmp_path / "s").exists()
    rc, err = _err([*base, "--camera", tmp_path / "3cam.toml"], capsys)  # one view: its name names no folder
    assert rc == 0, err
    load_scene(tmp_path / "s")
    # the Python API holds its views to the same rule
    import tomllib

    from workbench.psml import PSMLError
    from workbench.synth import synthesize

    table = tomllib.loads(cam)["camera"]
    with pytest.raises(PSMLError, match=r"the view's name '3cam' is not one a scene takes \(letters, digits"):
        synthesize(GRAMMARS / "house.psml", {}, [("front", table), ("3cam", table)], tmp_path / "api")
    assert not (tmp_path / "api").exists()


@pytest.mark.parametrize("origin", ["http://a:b", "http://a:99999", "http://a:", "http://user@a:80", "http://:80"])
def test_serve_refuses_an_allow_origin_that_is_no_origin(origin, capsys):
    from workbench.cli import build_parser

    with pytest.raises(SystemExit) as info:  # at the parser, before any server could start
        build_parser().parse_args(["serve", "--allow-origin", origin])
    err = capsys.readouterr().err
    assert info.value.code == 2 and f"argument --allow-origin: {origin!r} is not an origin like http://host:8080" in err


def test_synth_refuses_a_model_of_more_labels_than_a_scene_holds(tmp_path, capsys):
    """255 labels besides background: synth wrote a scene (its truth map using 255, the
    unlabelled value) that render and fit then refused; 300 gave a bare 'label ids must be in
    0..255'. Both are refused now, before anything is written, naming the grammar."""
    from workbench.model import MAX_LABELS

    cam = tmp_path / "cam.toml"
    cam.write_text('[camera]\nwidth = 64\nheight = 48\neye = [0.5, 0.5, 3.0]\ntarget = [0.5, 0.5, 0.0]\n')
    (tmp_path / "t.properties").write_text("w = 1\n")
    for n in (MAX_LABELS + 1, 300):
        names = ", ".join(f"l{i}" for i in range(n))
        rules = f'Axiom::i("box", {{1, 1, 1}}) split("x", {{{", ".join(["flt(1)"] * n)}}}){{{names}}};'
        g = tmp_path / f"m{n}.psml"
        g.write_text("grammar T { method main() { rules {\n" + rules + "\n} } }\n")
        rc, err = _err(["synth", g, "--truth", tmp_path / "t.properties", "--camera", cam, "--out", tmp_path / "s"],
                       capsys)  # fmt: skip
        assert rc == 1 and f"error: {g}: the truth's model has {n} labels besides background; a scene holds at most " \
                           f"{MAX_LABELS}" in err, err  # fmt: skip
        assert not (tmp_path / "s").exists()


def test_check_warns_of_more_labels_than_a_scene_holds(tmp_path, capsys):
    """check said "ok" for a grammar of 255 labels, which synth, render and scenes then refuse:
    it still says ok (the grammar is fine) but warns first, naming the count and the limit."""
    from workbench.model import MAX_LABELS

    for n, warned in ((MAX_LABELS, False), (MAX_LABELS + 1, True)):
        names = ", ".join(f"l{i}" for i in range(n))
        g = tmp_path / f"m{n}.psml"
        g.write_text("grammar T { method main() { rules {\n"
                     f'Axiom::i("box", {{1, 1, 1}}) split("x", {{{", ".join(["flt(1)"] * n)}}}){{{names}}};'
                     "\n} } }\n")  # fmt: skip
        assert main(["check", str(g)]) == 0
        out = capsys.readouterr().out
        warning = f"{g}: warning: the model at the properties' values has {n} labels; a scene, a render and synth " \
                  f"hold at most {MAX_LABELS} besides background"  # fmt: skip
        assert (warning in out) is warned, out
        assert f"{g}: ok: {n} visible terminal(s)" in out


def test_scribbles_of_another_size_are_refused_from_the_header(tmp_path, capsys):
    """A scribble file of the wrong size was decoded whole before its size was compared (a
    large one cost its decode first): now the header decides. Its pixel data is cut short here,
    so a decode would fail with another message; both commands name both files and sizes."""
    import io as _io

    from PIL import Image

    buf = _io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (300, 400, 4), np.uint8)).save(buf, "PNG")
    (tmp_path / "cut.png").write_bytes(buf.getvalue()[:2000])  # header whole, pixels cut
    photo = DATASETS / "facade" / "input.png"
    message = f"{tmp_path / 'cut.png'}: the scribbles are 400×300, the photo {photo} is 640×480: paint them on that photo"
    for argv in (["parse", photo, "--grammar", GRAMMARS / "artdeco.psml", "--quick", "--scribbles",
                  tmp_path / "cut.png", "--out", tmp_path / "o"],
                 ["classify", photo, "--scribbles", tmp_path / "cut.png", "--labels", "wall,window",
                  "--out", tmp_path / "o"]):  # fmt: skip
        rc, err = _err(argv, capsys)
        assert rc == 1 and message in err, err
    assert not (tmp_path / "o").exists()


def test_a_truth_or_start_file_with_a_key_the_grammar_lacks_is_warned_of_at_that_key(tmp_path, capsys):
    """A new user's find: `synth --truth` with `house.widht = 11` wrote a scene whose truth was
    the default width 8, silently (and three_blocks' init.properties was taken as a house's truth).
    Now each such key is warned of at its line with the closest name, as check and derive
    --properties do. A warning, not an error: artdeco.properties serves both facade grammars."""
    (tmp_path / "typo.properties").write_text("house.wallheight = 4\nhouse.widht = 11\n")
    cam = DATASETS / "three_blocks" / "scene.toml"
    house = GRAMMARS / "house.psml"
    rc, err = _err(["synth", house, "--truth", tmp_path / "typo.properties", "--camera", cam, "--out",
                    tmp_path / "s"], capsys)  # fmt: skip
    assert rc == 0 and f"{tmp_path / 'typo.properties'}:2:15: warning: 'house.widht' is no parameter this grammar " \
                       "reads, so it changes nothing (did you mean house.width?)" in err, err  # fmt: skip
    assert "house.width = 8\n" in (tmp_path / "s" / "truth.properties").read_text()  # the default, as warned
    rc, err = _err(["synth", house, "--truth", GRAMMARS / "house.properties", "--init",
                    DATASETS / "three_blocks" / "init.properties", "--camera", cam, "--out", tmp_path / "s2"], capsys)
    assert rc == 0 and "init.properties:2:18: warning: 'building.width' is no parameter this grammar reads" in err, err
    rc, err = _err(["synth", GRAMMARS / "house.psml", "--truth", GRAMMARS / "house.properties", "--camera", cam,
                    "--out", tmp_path / "s3"], capsys)  # fmt: skip
    assert rc == 0 and "warning" not in err, err  # a grammar's own properties: nothing to say
    assert main(["derive", str(house), "--properties", str(tmp_path / "typo.properties"), "--json",
                 str(tmp_path / "d.json")]) == 0  # fmt: skip
    assert f"{tmp_path / 'typo.properties'}:2:15: warning: 'house.widht' is no parameter this grammar reads" in \
           capsys.readouterr().err  # fmt: skip
