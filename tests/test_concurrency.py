"""One answer, whatever the threads: derivation, the objective and the workbench's state."""

import threading

import numpy as np
from conftest import DATASETS, GRAMMARS

from workbench.fit import objective_for
from workbench.psml import load_grammar
from workbench.scene import load_scene


def _thetas(params, n: int, seed: int) -> list[np.ndarray]:
    u = np.random.default_rng(seed).random((n, len(params)))
    return [params.from_unit(row) for row in u]


def _in_threads(work, chunks) -> list:
    results: list = [None] * len(chunks)
    errors: list = []
    barrier = threading.Barrier(len(chunks))

    def run(k):
        try:
            barrier.wait()  # all threads start together, so they really overlap
            results[k] = [work(x) for x in chunks[k]]
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(len(chunks))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    return results


def test_four_threads_derive_exactly_the_sequential_models():
    g = load_grammar(GRAMMARS / "facade.psml")
    ps = g.parameters
    chunks = [_thetas(ps, 200, seed) for seed in range(4)]
    sequential = [[g.derive(ps.as_dict(t)).fingerprint for t in chunk] for chunk in chunks]
    threaded = _in_threads(lambda t: g.derive(ps.as_dict(t)).fingerprint, chunks)
    assert threaded == sequential
    # and the models differ from θ to θ, so a mix-up could not pass unseen
    assert len({f for chunk in sequential for f in chunk}) == 800


def test_a_fresh_grammars_parameters_are_read_once_from_many_threads():
    g = load_grammar(GRAMMARS / "house.psml")
    sets = _in_threads(lambda _: g.parameters, [[0]] * 4)
    assert all(s[0] is sets[0][0] for s in sets)


def test_energies_from_threads_equal_the_sequential_ones():
    scene = load_scene(DATASETS / "house")
    obj = objective_for(scene)
    chunks = [_thetas(scene.parameters, 25, seed) for seed in range(3)]
    sequential = [[obj.energy(t) for t in chunk] for chunk in chunks]
    evals = obj.evaluations
    threaded = _in_threads(obj.energy, chunks)
    assert threaded == sequential
    assert obj.evaluations - evals == 75  # the counters are locked too


def test_the_label_map_an_objective_keeps_for_its_next_call_cannot_be_edited():
    """label_map(θ) returns the array the objective keeps for the next call at θ (energy, report,
    other threads): a caller zeroing it changed every later E there (red team, 2026-12-21)."""
    import pytest

    sc = load_scene(DATASETS / "three_blocks")
    obj = objective_for(sc)
    theta = sc.parameters.values
    e = obj.energy(theta)
    for lm in (obj.label_map(theta), obj.label_map(theta * 1.001)):
        with pytest.raises(ValueError, match="read-only"):
            lm[:] = 0
    obj.energy_and_gradient(theta)  # the gradient's render is kept too
    with pytest.raises(ValueError, match="read-only"):
        obj.label_map(theta)[0, 0] = 1
    assert obj.energy(theta) == e == objective_for(sc).energy(theta)


_CLOSED_ELSEWHERE = """
import sys
import threading
from workbench.render import contexts as C, gl_backend as G
from workbench.render.pyrender_backend import PyrenderLabelRenderer
from workbench.scene import load_scene

def check(ok):  # not `assert`: the script runs under -O too
    if not ok:
        raise SystemExit(f"the check at line {{sys._getframe(1).f_lineno}} failed")

s = load_scene({scene!r})
model, ids = s.grammar.derive(), {{l: k + 1 for k, l in enumerate(s.labels[1:])}}
want = G.GLLabelRenderer().render(model, s.camera, ids)
# 1. a drawn on the main thread, closed on another: the main thread's next bind flushed a's
# freed context (a segfault before the fix)
a, b = G.GLLabelRenderer(), G.GLLabelRenderer()
a.render(model, s.camera, ids)
pa = a._platform
t = threading.Thread(target=a.close)
t.start(); t.join()
check((b.render(model, s.camera, ids) == want).all())
check(pa._context is None and not C.waiting())  # freed, once no thread had it current
def meanwhile(first, then, action):
    # a thread draws with `first` and waits while this one runs `action`, then draws with
    # `then`: (its second map, what `action` returned)
    go, drawn, out = threading.Event(), threading.Event(), []
    def worker():
        first.render(model, s.camera, ids)
        drawn.set(); go.wait()
        out.append(then.render(model, s.camera, ids))
    t = threading.Thread(target=worker)
    t.start(); drawn.wait()
    r = action()
    go.set(); t.join()
    return out[0], r
# 2. c current in a thread that lives on, closed here; that thread then draws with d
c, d = G.GLLabelRenderer(), G.GLLabelRenderer()
drew, pc = meanwhile(c, d, lambda: (c._platform, c.close())[0])
check((drew == want).all() and pc._context is None and not C.waiting())
# 3. a renderer drawing again after close: it set up nothing on its new context, drawing with
# names of the old one (a wrong map, no error)
e = G.GLLabelRenderer()
e.render(model, s.camera, ids)
e.close()
check((e.render(model, s.camera, ids) == want).all())
# 4. the same with pyrender's renderer (its own OffscreenRenderer binds and destroys contexts):
# drawn here, closed on another thread, then a GL render here (a segfault before, 3 runs of 6);
# dropped on another thread (garbage collected there); drawn again after close
pwant = PyrenderLabelRenderer().render(model, s.camera, ids)
for drop in (False, True):
    p = PyrenderLabelRenderer()
    p.render(model, s.camera, ids)
    pp, box = p._renderer._platform, [p]
    t = threading.Thread(target=box.clear if drop else p.close)
    del p
    t.start(); t.join()
    check((G.GLLabelRenderer().render(model, s.camera, ids) == want).all())
    check(pp._context is None and not C.waiting())
q = PyrenderLabelRenderer()
q.render(model, s.camera, ids)
q.close()
check((q.render(model, s.camera, ids) == pwant).all())
# 5. a red-team's finds, 2026-12-21: pyrender made and destroyed contexts itself, on a change of
# size (OSMesa cannot resize) and from its own __del__ (which runs for a reference cycle whatever
# our finalizer does). Resized here while another thread has the old context current, then that
# thread draws (a segfault, 6 of 6 runs before); resized to draw another model of as many
# triangles (the old model's map, from stale buffers); a pyrender renderer in a cycle collected
# while another thread holds its context (then an AttributeError from an unrelated render)
import gc
small, m2 = s.camera.scaled(0.5), s.grammar.derive(s.parameters.as_dict(s.parameters.values * 1.15))
p = PyrenderLabelRenderer()
drew, got = meanwhile(p, G.GLLabelRenderer(), lambda: p.render(m2, small, ids))
check((drew == want).all() and (got == PyrenderLabelRenderer().render(m2, small, ids)).all())
check((got != PyrenderLabelRenderer().render(model, small, ids)).any())  # not the old model's map
gc.disable()
c, hold, drawn = PyrenderLabelRenderer(), threading.Event(), threading.Event()
def keep():
    c.render(model, s.camera, ids)
    drawn.set(); hold.wait()
t = threading.Thread(target=keep)
t.start(); drawn.wait()
pc = c._renderer._platform
c.me = c
del c
gc.collect()
check(pc._context is not None and C.waiting() == 1)  # the thread still has it current
hold.set(); t.join()
check((G.GLLabelRenderer().render(model, s.camera, ids) == want).all())
check(pc._context is None and not C.waiting())
gc.enable()
print("ok")
"""


def test_a_renderer_closed_on_another_thread_than_the_one_it_last_drew_on(tmp_path):
    """A GL renderer garbage-collected on a worker thread destroyed its OSMesa context while the
    main thread still had it current; the main thread's next bind then made Mesa flush freed
    memory: a segfault that killed a CI run (2026-12-21). Such a context now waits until no
    other living thread has it current. In a subprocess, so the old crash fails this test."""
    import subprocess
    import sys

    script = tmp_path / "closed_elsewhere.py"
    script.write_text(_CLOSED_ELSEWHERE.format(scene=str(DATASETS / "three_blocks")))
    for flags in ((), ("-O",)):  # -O: pyrender binds a context inside an `assert`, which it drops
        r = subprocess.run([sys.executable, *flags, str(script)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.strip() == "ok", (flags, r.returncode, r.stderr[-2000:])
        assert "Warning" not in r.stderr, r.stderr[-2000:]  # nothing said at exit either
