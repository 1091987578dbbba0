"""Many independent fits on Dask distributed: a ``LocalCluster`` on a laptop, or any running
scheduler by its address (``dask scheduler`` / ``dask worker`` by hand, dask-jobqueue on a batch
system, dask-kubernetes) with the same code.

One task per scene. A task loads its scene, fits it and writes the result set inside the worker
process, which derives and renders with its own OSMesa context (one per process, made on first
use); only a short summary row travels back. A scene that fails returns its error and the others
go on.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

SCHEDULER_TIMEOUT = 20.0  # seconds to reach a scheduler given by address (WORKBENCH_SCHEDULER_TIMEOUT)


def scheduler_timeout() -> float:
    """:data:`SCHEDULER_TIMEOUT`, or the seconds ``WORKBENCH_SCHEDULER_TIMEOUT`` gives (a cluster
    whose scheduler starts slowly wants more; a script that must fail fast, less)."""
    text = os.environ.get("WORKBENCH_SCHEDULER_TIMEOUT", "").strip()
    if not text:
        return SCHEDULER_TIMEOUT
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value <= 3600:
        raise ValueError(f"WORKBENCH_SCHEDULER_TIMEOUT={text!r}: give the seconds to wait for the scheduler, "
                         "more than 0 and at most 3600")  # fmt: skip
    return value


@contextmanager
def engine(scheduler: str | None = None, workers: int | None = None) -> Iterator:
    """A ``distributed.Client``: on the scheduler at ``scheduler`` (``tcp://host:8786``), or on a
    ``LocalCluster`` of ``workers`` single-threaded processes (default: one per core), bound to
    127.0.0.1 with no dashboard, closed on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        wait = scheduler_timeout()
        try:
            client = Client(scheduler, timeout=wait)
        except (OSError, TimeoutError) as e:
            raise OSError(f"cannot reach the Dask scheduler at {scheduler} within {wait:g} s ({type(e).__name__}: "
                          f"{e}); start one with `dask scheduler` and workers with `dask worker ADDRESS` (or wait "
                          "longer: WORKBENCH_SCHEDULER_TIMEOUT=SECONDS)") from None  # fmt: skip
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    n = workers or os.cpu_count() or 1
    # no statistical profiler in the workers (a thread sampling every task's stack each 10 ms,
    # for a dashboard this cluster does not have): an Art-deco fit took 28-31 s in a worker with
    # it, 24-27 s without in two runs of three (docs/history.md, Speed)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        with _sigint_ignored():  # the worker processes start now and keep it (a spawn inherits it)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None)  # fmt: skip
        with cluster, Client(cluster) as client:
            yield client


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored meanwhile (on the main thread, where Python handles it): a terminal's Ctrl-C
    reaches the whole process group, and it is the parent's to act on (write the summary); a
    worker that took it printed a traceback per process. A Ctrl-C while the workers start is lost."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def n_workers(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


def fit_one(scene_path: str, out: str, method: str, settings: dict) -> dict:
    """Fit one scene and write its result set to ``out`` (runs in a worker); a summary row."""
    from .fit import fit, objective_for, write_fit
    from .scene import load_scene

    scene = load_scene(scene_path)
    obj = objective_for(scene)
    return summary_row(write_fit(scene, obj, fit(scene, method, objective=obj, **settings), out))


def summary_row(doc: dict) -> dict:
    """A scene's row of ``summary.json`` from its ``result.json`` document."""
    row = {k: doc[k] for k in ("energy", "initial_energy", "iterations", "renders", "seconds")}
    truth = doc.get("truth") or {}
    for k in ("max_error_pct", "pixel_accuracy", "mean_iou"):
        if k in truth:
            row[k] = truth[k]
    return row


def scene_names(paths: list[Path]) -> list[str]:
    """A folder name per scene (``scene.toml``'s folder), made unique with ``-2``, ``-3``… against
    every name already given (two ``x`` and an ``x-2`` once shared ``out/x-2/``, one result lost),
    and never ``summary.json``, ``.`` or ``..`` (those become ``scene``)."""
    names, used = [], set()
    for p in paths:
        base = p.parent.name if p.name == "scene.toml" else p.stem
        base = "scene" if base in ("", ".", "..", "summary.json") else base
        name, k = base, 1
        while name in used:
            k += 1
            name = f"{base}-{k}"
        used.add(name)
        names.append(name)
    return names


def fit_many(scenes: list[Path], out: Path, client, *, method: str = "robust", settings: dict | None = None,
             force: bool = False, on_done: Callable[[str, dict], None] | None = None) -> dict:  # fmt: skip
    """Fit every scene on ``client`` into ``out/<name>/``; the ``summary.json`` document.

    A scene whose ``out/<name>/result.json`` exists is skipped unless ``force`` (its row keeps the
    numbers of the run that fitted it). ``on_done(name, row)`` is called as each task completes
    (a progress bar). On Ctrl-C the scenes not yet finished are cancelled and ``summary.json`` is
    written with what finished (the others ``"interrupted"``) and :class:`Interrupted` raised:
    every finished scene's result set is already in place, so a second run fits only the rest."""
    from distributed import as_completed

    from .io import write_json_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = dict(settings or {})
    rows: dict[str, dict] = {}
    futures = {}
    t0, started = time.perf_counter(), time.time()
    earlier = _earlier_rows(out / "summary.json")

    def summary() -> dict:
        doc = {"method": method, "settings": settings, "workers": n_workers(client),
               "wall_seconds": time.perf_counter() - t0,
               "failed": sum(r["status"] == "failed" for r in rows.values()),
               "scenes": {n: rows[n] for n in scene_names(scenes)}}  # fmt: skip
        write_json_atomic(out / "summary.json", doc)
        return doc

    try:
        for name, path in zip(scene_names(scenes), scenes):
            if not force and (out / name / "result.json").is_file():
                row = _finished_row(out / name / "result.json", path) or earlier.get(name, {})
                row = row if row.get("scene") == str(path) and "energy" in row else {}
                rows[name] = {**row, "scene": str(path), "status": "skipped",
                              "note": "finished before (--force fits again)"}  # fmt: skip
                if on_done:
                    on_done(name, rows[name])
                continue
            key = f"fit-{name}-{time.time_ns()}"  # unique: the scheduler may hold an earlier run's task
            fut = client.submit(fit_one, str(path), str(out / name), method, settings, pure=False, key=key)
            futures[fut] = (name, path)
        for fut in as_completed(futures):
            name, path = futures[fut]
            try:
                rows[name] = {"scene": str(path), "status": "done", **fut.result()}
            except Exception as e:  # the scene's own error (a PSMLError names file:line:col); the others go on
                rows[name] = {"scene": str(path), "status": "failed", "error": f"{type(e).__name__}: {e}"}
            if on_done:
                on_done(name, rows[name])
    except KeyboardInterrupt:
        client.cancel([fut for fut, (name, _) in futures.items() if name not in rows])
        for name, path in zip(scene_names(scenes), scenes):  # submitted or not yet
            if name in rows:
                continue
            row = _finished_row(out / name / "result.json", path, since=started)  # done before the scheduler said so
            rows[name] = {**row, "status": "done"} if row else {"scene": str(path), "status": "interrupted",
                                                              "note": "Ctrl-C before it finished"}  # fmt: skip
        raise Interrupted(summary()) from None
    return summary()


class Interrupted(KeyboardInterrupt):
    """Ctrl-C in :func:`fit_many`, after ``summary.json`` was written (``doc``)."""

    def __init__(self, doc: dict) -> None:
        super().__init__()
        self.doc = doc


def _finished_row(result: Path, scene: Path, since: float | None = None) -> dict:
    """The summary row of a finished scene's own ``result.json`` ({} if unreadable, another
    scene's, or older than ``since``, a time.time(): an earlier run's, under ``--force``)."""
    import json

    try:
        if since is not None and result.stat().st_mtime < since:
            return {}
        doc = json.loads(result.read_text(encoding="utf-8"))
        return {"scene": str(scene), **summary_row(doc)} if doc.get("scene") == str(scene) else {}
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return {}


def _earlier_rows(path: Path) -> dict[str, dict]:
    """The scene rows of an earlier run's summary.json ({} if there is none or it is unreadable)."""
    import json

    try:
        rows = json.loads(path.read_text(encoding="utf-8")).get("scenes", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return {k: v for k, v in rows.items() if isinstance(v, dict)} if isinstance(rows, dict) else {}


def table(doc: dict) -> str:
    lines = ["| scene | status | energy | iterations | renders | seconds | worst error % | note |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    def num(r: dict, k: str, f: str) -> str:
        return format(r[k], f) if k in r else ""

    for name, r in doc["scenes"].items():
        note = r.get("error") or r.get("note") or ""
        lines.append(f"| {name} | {r['status']} | {num(r, 'energy', '.1f')} | {num(r, 'iterations', 'd')} | "
                     f"{num(r, 'renders', 'd')} | {num(r, 'seconds', '.1f')} | {num(r, 'max_error_pct', '.3f')} | "
                     f"{note.splitlines()[0] if note else ''} |")  # fmt: skip
    return "\n".join(lines)


__all__ = ["Interrupted", "engine", "fit_many", "fit_one", "scene_names", "summary_row", "table"]
