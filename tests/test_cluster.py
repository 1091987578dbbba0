"""``workbench fit-many`` on real Dask clusters: a LocalCluster of 2 worker processes, and a
scheduler and a worker started as separate processes with the ``dask`` command line."""

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import DATASETS, free_port, run_cli, scene_copy, wait_for

pytest.importorskip("distributed")

SCENES = ("three_blocks", "silo", "house")
ARGS = ("--method", "gd", "--max-iter", "3", "--quiet")


def direct_params(name: str) -> dict:
    """The same fit in this process, without Dask."""
    from workbench.fit import fit
    from workbench.scene import load_scene

    scene = load_scene(DATASETS / name / "scene.toml")
    res = fit(scene, "gd", max_iter=3)
    return scene.parameters.as_dict(res.theta)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    good = [scene_copy(root / n, n).rename(root / n / n) for n in SCENES]  # folders named as the scenes
    broken = scene_copy(root / "broken", "three_blocks").rename(root / "broken" / "broken")
    grammar = broken / "broken.psml"
    grammar.write_text("grammar Broken {\n  method main() { rules { Axiom::i(\"box\" {a}; } }\n}\n")
    toml = (broken / "scene.toml").read_text()
    start = toml.index('grammar = "') + len('grammar = "')
    end = toml.index('"', start)
    (broken / "scene.toml").write_text(toml[:start] + str(grammar) + toml[end:])
    return good, broken


def test_a_local_cluster_of_two_fits_three_scenes_and_reports_a_broken_one(scenes, tmp_path):
    good, broken = scenes
    out = tmp_path / "out"
    rc, stdout, stderr = run_cli("fit-many", *good, broken, "--out", out, "--workers", "2", *ARGS[:-1], timeout=300)
    assert rc == 1, stderr  # one scene failed: the exit code says so
    doc = json.loads((out / "summary.json").read_text())
    assert doc["workers"] == 2 and doc["failed"] == 1
    for d in good:
        row = doc["scenes"][d.name]
        assert row["status"] == "done" and row["iterations"] == 3
        result = json.loads((out / d.name / "result.json").read_text())
        want = direct_params(d.name)
        assert result["params"] == pytest.approx(want, rel=1e-12)  # the same θ as a fit here
    bad = doc["scenes"]["broken"]
    assert bad["status"] == "failed" and "broken.psml:2:" in bad["error"]
    assert "broken.psml:2:" in stderr and "| failed |" in stdout
    # a second run skips what is finished; --force fits again
    before = (out / good[0].name / "result.json").stat().st_mtime_ns
    rc, stdout, _ = run_cli("fit-many", *good, "--out", out, "--workers", "2", *ARGS[:-1], timeout=300)
    assert rc == 0 and stdout.count("| skipped |") == 3
    assert (out / good[0].name / "result.json").stat().st_mtime_ns == before
    again = json.loads((out / "summary.json").read_text())
    for d in good:  # the rewritten summary keeps each skipped scene's numbers from the run that fitted it
        row, first = again["scenes"][d.name], doc["scenes"][d.name]
        assert row["status"] == "skipped" and (row["energy"], row["renders"]) == (first["energy"], first["renders"])
    rc, stdout, _ = run_cli("fit-many", good[0], "--out", out, "--workers", "1", "--force", *ARGS[:-1], timeout=300)
    assert rc == 0 and "| done |" in stdout
    assert (out / good[0].name / "result.json").stat().st_mtime_ns != before


def test_names_are_made_unique():
    from pathlib import Path

    from workbench.cluster import scene_names

    paths = [Path("a/s/scene.toml"), Path("b/s/scene.toml"), Path("c/t.toml"), Path("d/s/scene.toml")]
    assert scene_names(paths) == ["s", "s-2", "t", "s-3"]
    # a folder already named like a renamed one, and names that are not folders of their own
    tricky = [Path(p) for p in ("a/x/scene.toml", "b/x/scene.toml", "c/x-2/scene.toml", "d/summary.json/scene.toml",
                                "/scene.toml", "e/../scene.toml", "f/x-2/scene.toml")]  # fmt: skip
    assert scene_names(tricky) == ["x", "x-2", "x-2-2", "scene", "scene-2", "scene-3", "x-2-3"]


def test_a_scheduler_and_a_worker_started_with_the_dask_command_line(scenes, tmp_path):
    good, _ = scenes
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]  # fmt: skip
    try:
        from distributed import Client

        wait_for(lambda: _reachable(address), timeout=60, every=0.5)
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nworkers", "1",
                                       "--nthreads", "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))  # fmt: skip
        with Client(address, timeout=30) as c:
            wait_for(lambda: len(c.scheduler_info()["workers"]) == 1, timeout=60, every=0.5)
        out = tmp_path / "out"
        rc, _, stderr = run_cli("fit-many", *good[:2], "--out", out, "--scheduler", address, *ARGS, timeout=300)
        assert rc == 0, stderr
        doc = json.loads((out / "summary.json").read_text())
        assert doc["workers"] == 1 and doc["failed"] == 0
        for d in good[:2]:
            assert json.loads((out / d.name / "result.json").read_text())["params"] == pytest.approx(
                direct_params(d.name), rel=1e-12)  # fmt: skip
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def _reachable(address: str) -> bool:
    from distributed import Client

    try:
        with Client(address, timeout=2):
            return True
    except (OSError, TimeoutError):
        return False


def test_an_unreachable_scheduler_is_one_line_with_what_to_do(scenes, tmp_path):
    good, _ = scenes
    t = time.monotonic()
    env = {**os.environ, "WORKBENCH_SCHEDULER_TIMEOUT": "2"}  # (20 s by default)
    rc, _, stderr = run_cli("fit-many", good[0], "--out", tmp_path, "--scheduler", f"tcp://127.0.0.1:{free_port()}",
                            "--quiet", timeout=120, env=env)  # fmt: skip
    assert rc == 1 and time.monotonic() - t < 90
    (line,) = [x for x in stderr.strip().splitlines() if x]
    assert line.startswith("error: cannot reach the Dask scheduler at tcp://127.0.0.1:") and "dask scheduler" in line
    assert "within 2 s" in line, line
    rc, _, stderr = run_cli("fit-many", good[0], "--out", tmp_path, "--scheduler", f"tcp://127.0.0.1:{free_port()}",
                            env={**env, "WORKBENCH_SCHEDULER_TIMEOUT": "soon"})  # fmt: skip
    assert rc == 1 and "WORKBENCH_SCHEDULER_TIMEOUT='soon': give the seconds" in stderr


def _profiling() -> bool:
    from distributed import get_worker

    return "profile" in get_worker().periodic_callbacks


def test_the_local_cluster_does_not_profile_its_workers():
    """Dask's statistical profiler (the stack of each running task every 10 ms, for a dashboard
    the local cluster does not have) slowed an Art-deco fit by a sixth: engine() turns it off."""
    from workbench.cluster import engine

    with engine(None, 1) as client:
        assert client.submit(_profiling).result() is False
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, processes=True, host="127.0.0.1", dashboard_address=None) as c, Client(c) as cl:
        assert cl.submit(_profiling).result() is True  # Dask's default, which the test must tell apart


def test_ctrl_c_keeps_the_finished_scenes_and_a_second_run_fits_the_rest(scenes, tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C, once the first scene's result
    set is in place while the others wait for the one worker."""
    import os
    import signal

    good, _ = scenes
    out = tmp_path / "out"
    argv = ["fit-many", *map(str, good), "--out", str(out), "--workers", "1", *ARGS]
    # Python's own SIGINT handler first: CI's background shell may hand the child SIGINT ignored
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from workbench.cli import main; sys.exit(main(sys.argv[1:]))")  # fmt: skip
    p = subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)  # fmt: skip
    try:
        wait_for(lambda: p.poll() is not None or any((out / d.name / "result.json").is_file() for d in good),
                 timeout=240, every=0.02)  # fmt: skip
        assert p.poll() is None, p.communicate()  # still fitting the others
        os.killpg(p.pid, signal.SIGINT)  # the parent and the Dask worker processes
        _, err = p.communicate(timeout=120)
    finally:
        p.kill()
    assert p.returncode == 130 and "Traceback" not in err, err
    doc = json.loads((out / "summary.json").read_text())
    status = {n: r["status"] for n, r in doc["scenes"].items()}
    finished = {n for n, v in status.items() if v == "done"}
    assert set(status.values()) == {"done", "interrupted"}, status
    for name in finished:  # each with its result set, and its numbers in the summary
        result = json.loads((out / name / "result.json").read_text())
        assert doc["scenes"][name]["energy"] == result["energy"]
    assert f"interrupted: {len(finished)} of {len(good)} scenes fitted" in err and "cancelled" in err
    # a cancelled task already running may still finish and write its set: a second run skips it too
    existing = {d.name for d in good if (out / d.name / "result.json").is_file()}
    assert finished <= existing and len(existing) < len(good)  # the queued one never started
    (out / "summary.json").unlink()  # the skipped scenes' numbers must come from their own result sets
    rc, _, err = run_cli(*argv, timeout=300)
    assert rc == 0, err
    again = json.loads((out / "summary.json").read_text())["scenes"]
    for d in good:
        result = json.loads((out / d.name / "result.json").read_text())
        assert again[d.name]["status"] == ("skipped" if d.name in existing else "done")
        assert again[d.name]["energy"] == result["energy"]  # a skipped scene's numbers from its own result set
