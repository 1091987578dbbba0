"""The browser server as an attacker meets it: other origins, other hosts, no token, and page
values the real page never sends (spoken over viser's own protocol), on a real viser server."""

import http.client
import threading
import time

import numpy as np
import pytest
from conftest import DATASETS, PageClient, free_port, wait_for
from websockets.exceptions import InvalidStatus

from workbench.psml import Limits
from workbench.viewer import Workbench
from workbench.viewer.guard import Access


@pytest.fixture(scope="module")
def wb(tmp_path_factory):
    root = tmp_path_factory.mktemp("root")
    wb = Workbench(DATASETS / "three_blocks", port=free_port(), root=root)
    wb.panels._method.value = "gd"  # these tests step the paper's descent (the page's default is robust)
    yield wb
    wb.close()


def _get(port: int, path: str = "/", host: str | None = None) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path, headers={"Host": host or f"127.0.0.1:{port}"})
    return conn.getresponse()


def test_a_foreign_origin_is_refused_before_any_message_and_the_own_origin_works(wb):
    port = wb.server.get_port()
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null", ""):
        with pytest.raises(InvalidStatus) as info:
            PageClient(port, origin=origin)
        assert info.value.response.status_code == 403
        assert b"only the workbench's own page may connect" in info.value.response.body
    for own in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
        page = PageClient(port, origin=own)
        assert len(page.ws.recv(timeout=10)) > 0  # the server talks to its own page
        page.close()


def test_a_page_reaching_the_port_under_another_host_name_is_refused(wb):
    port = wb.server.get_port()
    # DNS rebinding: evil.example resolves to 127.0.0.1, so the browser sends that Host
    bad = _get(port, host=f"evil.example:{port}")
    assert bad.status == 403 and b"unknown Host" in bad.read()
    good = _get(port)
    assert good.status == 200 and b"<html" in good.read().lower()


def test_a_non_loopback_server_wants_its_token_and_remembers_it_in_a_cookie():
    wb = Workbench(DATASETS / "three_blocks", host="0.0.0.0", port=free_port())
    try:
        port, token = wb.server.get_port(), wb.access.token
        assert token and len(token) >= 24 and wb.url.endswith(f"/?token={token}")
        bare = _get(port)
        assert bare.status == 403 and b"needs its token" in bare.read()
        assert _get(port, "/?token=wrong").status == 403
        ok = _get(port, f"/?token={token}")
        assert ok.status == 200
        cookie = ok.getheader("Set-Cookie")
        assert cookie.startswith(f"workbench_token={token};") and "HttpOnly" in cookie
        with pytest.raises(InvalidStatus):  # same origin but no token: refused
            PageClient(port, origin=f"http://127.0.0.1:{port}")
        page = PageClient(port, origin=f"http://127.0.0.1:{port}",
                          additional_headers={"Cookie": f"workbench_token={token}"})  # fmt: skip
        assert len(page.ws.recv(timeout=10)) > 0
        page.close()
    finally:
        wb.close()


def test_allow_origin_adds_exactly_that_origin():
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    access = Access.for_host("127.0.0.1", ("http://lab-pc:9000",))
    assert access.token is None

    def req(origin, host="127.0.0.1:8080"):
        return Request("/", Headers({"Host": host, "Upgrade": "websocket", "Origin": origin}))

    assert access.refusal(8080, req("http://lab-pc:9000", host="lab-pc:9000")) is None
    assert access.refusal(8080, req("http://127.0.0.1:8080")) is None
    assert "refused" in access.refusal(8080, req("http://lab-pc:9001"))
    assert "refused" in access.refusal(8080, req("http://127.0.0.1:8081"))  # another port's page
    with pytest.raises(ValueError, match="not an origin"):
        Access.for_host("127.0.0.1", ("lab-pc:9000/path",))


def test_a_busy_port_is_an_error_not_a_silent_move(wb):
    with pytest.raises(OSError, match=f"port {wb.server.get_port()} is in use"):
        Workbench(DATASETS / "three_blocks", port=wb.server.get_port())


@pytest.fixture()
def page(wb):
    p = PageClient(wb.server.get_port())
    p.ws.recv(timeout=10)
    yield p
    p.close()


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_save_and_export_stay_inside_the_root(wb, page, tmp_path):
    outside = tmp_path / "victim"
    for escape in ("../victim", str(outside), "a/../../victim", "/etc"):
        page.update(wb.panels._out, escape)
        wait_for(lambda e=escape: wb.panels._out.value == e)
        for button in ("Save parameters", "Export"):
            wb.panels._files_msg.content = ""
            page.update(wb.panels.buttons[button], True)
            msg = wait_for(lambda: wb.panels._files_msg.content)
            assert msg.startswith("**Refused**: output folder") and "is outside" in msg, msg
    assert not outside.exists() and _files(wb.root) == []
    page.update(wb.panels._out, "inside/here")
    wait_for(lambda: wb.panels._out.value == "inside/here")
    page.update(wb.panels.buttons["Save parameters"], True)
    wait_for(lambda: (wb.root / "inside" / "here" / "params.properties").is_file())


def test_open_accepts_only_an_offered_scene(wb, page):
    before = wb.scene.path
    for value in ("../../etc", str(DATASETS / "facade"), "facade/../../x"):
        page.update(wb.panels._scene, value)
        wait_for(lambda v=value: wb.panels._scene.value == v)
        page.update(wb.panels.buttons["Open scene"], True)
        msg = wait_for(lambda: wb.panels._scene_msg.content.startswith("**Refused**") and wb.panels._scene_msg.content)
        assert "scene" in msg and "not one of the offered choices" in msg
        assert wb.scene.path == before
        wb.panels._scene_msg.content = ""


def test_slider_and_number_values_must_be_finite_and_in_bounds(wb, page):
    wb.reset()
    wait_for(lambda: np.array_equal(wb.theta, wb.theta0))
    hi = float(wb.objective.params.upper[0])
    for bad in (float("nan"), float("inf"), hi * 10):
        wb.panels._param_msg.content = ""
        page.update(wb.panels._sliders[0], bad)
        msg = wait_for(lambda: wb.panels._param_msg.content)
        assert msg == f"**Refused**: θ must be {len(wb.theta)} finite numbers within the parameters' bounds"
        assert np.array_equal(wb.theta, wb.theta0)
        wb.reset()
    page.update(wb.panels._method, "rm -rf")
    wait_for(lambda: wb.panels._method.value == "rm -rf")
    page.update(wb.panels.buttons["Run"], True)
    msg = wait_for(lambda: wb.panels._status.content.startswith("**Refused**") and wb.panels._status.content)
    assert "method" in msg and "not one of the offered choices" in msg
    page.update(wb.panels._method, "gd")
    page.update(wb.panels._gamma, float("nan"))
    wait_for(lambda: wb.panels._gamma.value != wb.panels._gamma.value)  # NaN arrived
    wb.panels._status.content = ""
    page.update(wb.panels.buttons["Run"], True)
    msg = wait_for(lambda: wb.panels._status.content)
    assert msg.startswith("**Refused**: γ must be a finite number")
    assert wb.fit_thread is None or not wb.fit_thread.is_alive()
    page.update(wb.panels._gamma, 0.02)


def test_a_refused_slider_value_is_undone_before_the_refusal_shows(wb, page, monkeypatch):
    # a slow restore (a busy machine) must not land after the next value the page sends
    wb.reset()
    wait_for(lambda: np.array_equal(wb.theta, wb.theta0))
    restore = wb.panels.set_slider_values

    def slow_restore(theta):
        time.sleep(0.5)
        restore(theta)

    monkeypatch.setattr(wb.panels, "set_slider_values", slow_restore)
    wb.panels._param_msg.content = ""
    page.update(wb.panels._sliders[0], float("nan"))
    wait_for(lambda: wb.panels._param_msg.content)
    assert [s.value for s in wb.panels._sliders] == [float(v) for v in wb.theta0]


def test_slider_moves_and_history_jumps_from_the_page_at_once_leave_the_sliders_showing_theta(wb, page, monkeypatch):
    # viser runs each page callback in its thread pool: a slider read must not interleave with a jump
    forget = wb.fitter.forget_stepper

    def slow_forget():  # a busy machine, between reading the sliders and requesting their θ
        time.sleep(0.05)
        forget()

    monkeypatch.setattr(wb.fitter, "forget_stepper", slow_forget)
    wb.reset()
    for _ in range(3):
        wb.step()
    n = len(wb.history)
    assert n == 4
    lo, hi = float(wb.objective.params.lower[0]), float(wb.objective.params.upper[0])
    values = np.linspace(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), 40)
    for k, v in enumerate(values):
        page.update(wb.panels._sliders[0], float(v))
        page.update(wb.panels._history, k % n)

    def settled():
        shown = np.array([s.value for s in wb.panels._sliders])
        return wb._renderer.idle.is_set() and np.allclose(shown, wb.theta, rtol=0, atol=1e-12)

    time.sleep(1.0)
    wait_for(settled)
    time.sleep(0.5)  # and it stays so: no late callback moves θ away from the sliders
    assert settled(), ([s.value for s in wb.panels._sliders], wb.theta)


SLOW = """grammar Slow {
    method main() {
        rules {
            Axiom::i("box", {400, 1, 1}) repeat("x", 1){a};
            a : scope.sx > 99 : {b};
""" + "".join(f"            a : scope.tx < {-k - 1} : {{b}};\n" for k in range(1000)) + """
            a::i("box", {1, 1, 1}){south};
        }
    }
}
"""


def test_apply_runs_off_the_render_worker_and_can_be_cancelled(wb, monkeypatch):
    import workbench.viewer.app as app

    monkeypatch.setattr(app, "APPLY_LIMITS", Limits(max_seconds=120.0))  # the step budget ends it, not the clock
    wb.reset()
    good = wait_for(lambda: wb.model)
    wb.apply_grammar(SLOW)  # 400 shapes × 1000 conditions: ~1.2 M steps, over the budget
    assert "applying…" in wb.panels._grammar_msg.content
    # the last good model stays live: a render of a new θ happens while Apply works
    done = wb.renders_done
    wb.request(wb.theta0 * 1.01)
    wait_for(lambda: wb.renders_done > done, timeout=10)
    assert not wb.apply_idle.is_set()
    assert wb.cancel_apply()
    assert wb.apply_idle.wait(10)
    assert "cancelled; the last good model is kept" in wb.panels._grammar_msg.content
    assert not wb.cancel_apply()  # nothing left to stop (the page's Cancel then says so)
    wb.apply_grammar(SLOW)
    wb.apply_grammar(SLOW)  # one runs (the first, cancelled by this one), one waits
    assert wb.cancel_apply() and wb.apply_idle.wait(10)
    assert not wb.cancel_apply()  # the dropped one never ran: it had left an Apply "running" (a review)
    assert len(wb.model.terminals) == len(good.terminals)
    for _ in range(5):  # clicks pile up no work: each cancels the one before, one thread does them
        wb.apply_grammar(SLOW)
    assert sum(t.name == "workbench-apply" for t in threading.enumerate()) == 1
    assert wb.apply_idle.wait(30)  # left alone, the step budget ends the last with a positioned error
    msg = wb.panels._grammar_msg.content
    assert "**Error** (the last good model is kept)" in msg and "evaluation steps" in msg
    assert len(wb.model.terminals) == len(good.terminals)


def test_an_apply_superseded_while_it_runs_says_nothing_of_being_cancelled(wb, monkeypatch):
    import workbench.viewer.app as app

    monkeypatch.setattr(app, "APPLY_LIMITS", Limits(max_seconds=120.0))
    said = []
    done = wb.panels.apply_done

    def recording(msg, **kw):  # the real apply_done, with every message kept
        said.append(msg)
        done(msg, **kw)

    monkeypatch.setattr(wb.panels, "apply_done", recording)
    wb.apply_grammar(SLOW)
    wait_for(lambda: not wb._applier.waiting)  # the worker has taken it
    wb.apply_grammar(SLOW)  # supersedes it: the first stops, the second runs to its step budget
    assert wb.apply_idle.wait(60)
    assert len(said) == 1 and "evaluation steps" in said[0], said
    assert not any("cancelled" in m for m in said)


def test_a_theta_read_for_a_session_since_replaced_is_not_rendered(wb):
    wb.reset()
    wait_for(lambda: wb._renderer.idle.is_set())
    done, before = wb.renders_done, wb.theta.copy()
    msg = wb.panels._grammar_msg.content
    wb.request(np.append(wb.theta, 1.0))  # one parameter too many: read before an Apply changed the vector
    wb.refresh(np.append(wb.theta, 1.0))  # and one posted before it
    time.sleep(0.5)
    assert wb.renders_done == done and np.array_equal(wb.theta, before)
    assert wb.panels._grammar_msg.content == msg  # no "render failed"


def test_an_upload_during_apply_is_kept(wb):
    wb.reset()
    s = wb.scene
    text = s.grammar.source.replace("rules {", "rules {\n" + "".join(
        f"            zz{k} : scope.sx < 0 : {{zz}};\n" for k in range(5)), 1)  # same labels, new text
    serial = wb.state.serial
    layer = np.full(s.likelihood.shape, 0.25, np.float32)
    wb.apply_grammar(text)
    assert wb.set_likelihood_layer("east", layer, serial)
    assert wb.apply_idle.wait(30)
    assert wb.panels._grammar_msg.content == "Applied."
    assert wb.scene.grammar.source == text.replace("\r", "")
    k = wb.scene.labels.index("east")
    np.testing.assert_allclose(wb.scene.likelihood.prob[k], 0.25, atol=1e-6)  # the upload survived
    np.testing.assert_allclose(wb.objective.likelihood.prob[k], 0.25, atol=1e-6)  # and is scored
    wb.apply_grammar(s.grammar.source)
    assert wb.apply_idle.wait(30)


def test_work_for_a_scene_that_was_closed_is_dropped(wb):
    old = wb.state
    wb.open_scene("three_blocks")
    layer = np.zeros(old.scene.likelihood.shape, np.float32)
    assert not wb.set_likelihood_layer("east", layer, old.serial)
    assert wb.scene.likelihood.prob.max() > 0.5
    time.sleep(0.2)


def _serve(*args):
    """``workbench serve ARGS`` in its own process; returns it and the lines it printed up to its URL."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "workbench.cli", "serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line.strip())
        if line.startswith("workbench: http") or not line:
            return proc, lines
    proc.kill()
    raise AssertionError(lines)


def test_serve_prints_a_plain_url_on_loopback_and_a_token_url_with_a_warning_elsewhere():
    port = free_port()
    proc, lines = _serve("--port", str(port))
    try:
        assert lines[-1] == f"workbench: http://127.0.0.1:{port}  (Ctrl-C to stop)"
        assert not any(line.startswith("warning") for line in lines)
        assert _get(port).status == 200
    finally:
        proc.terminate()
        proc.wait(10)
    port = free_port()
    proc, lines = _serve("--host", "0.0.0.0", "--port", str(port))
    try:
        warning = next(line for line in lines if line.startswith("warning:"))
        assert "serving on 0.0.0.0, not this machine only" in warning
        url = lines[-1].split()[1]
        assert url.startswith(f"http://127.0.0.1:{port}/?token=")
        assert _get(port).status == 403 and _get(port, url[url.index("/?"):]).status == 200
    finally:
        proc.terminate()
        proc.wait(10)


def test_two_open_clicks_at_once_leave_one_working_page(wb):
    threads = [threading.Thread(target=wb.open_scene, args=(n,)) for n in ("house", "mug", "house", "mug")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    labels = wb.scene.labels
    assert len(wb.panels._sliders) == len(wb.objective.params)  # the widgets of the scene on show
    assert wb.panels._views[-len(labels):] == tuple(f"mask: {lab}" for lab in labels)
    wb.open_scene("three_blocks")
    assert len(wb.panels._sliders) == len(wb.objective.params) == 7


def test_an_upload_for_a_scene_closed_meanwhile_is_dropped_quietly(wb):
    serial = wb.state.serial
    wb.open_scene("house")  # has no label "north"
    try:
        assert not wb.set_likelihood_layer("north", np.zeros((480, 640), np.float32), serial)
        assert not wb.set_likelihood(np.zeros((4, 480, 640), np.float32), serial)
    finally:
        wb.open_scene("three_blocks")


def test_unwritable_output_folders_give_a_message(wb, page):
    (wb.root / "afile").write_text("x")
    # checked before anything is written (io.check_file_out), each with why and what to do
    a_file = f"{wb.root / 'afile'} is a file, so no folder can be made under it; write to another file or folder"
    for folder, reason in (("a" * 300, "cannot write here (File name too long)"), ("afile/sub", a_file),
                           ("afile", a_file)):  # fmt: skip
        page.update(wb.panels._out, folder)
        wait_for(lambda f=folder: wb.panels._out.value == f)
        wb.panels._files_msg.content = ""
        page.update(wb.panels.buttons["Save parameters"], True)
        msg = wait_for(lambda: wb.panels._files_msg.content)
        assert reason in msg and "Traceback" not in msg, msg
    (wb.root / "afile").unlink()


def test_export_stays_out_of_the_root_itself_and_out_of_linked_folders(wb, tmp_path):
    from workbench.viewer.inputs import InputError

    with pytest.raises(InputError, match="is outside"):
        wb.export(".")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (wb.root / "res").mkdir()
    (wb.root / "res" / "masks").symlink_to(outside)
    from workbench.psml import PSMLError

    with pytest.raises(PSMLError, match="through a symbolic link out of the output folder"):
        wb.export("res")
    assert list(outside.iterdir()) == []


def test_an_oversized_upload_is_forgotten_before_it_is_buffered(wb, page):
    states = wb.server.gui._current_file_upload_states
    uuid = wb.panels._upload_buttons["scribbles"]._impl.uuid
    page.send({"type": "FileTransferStartUpload", "source_component_uuid": uuid, "transfer_uuid": "big",
               "filename": "big.png", "mime_type": "image/png", "part_count": 100000, "size_bytes": 10**11})
    page.send({"type": "FileTransferStartUpload", "source_component_uuid": uuid, "transfer_uuid": "small",
               "filename": "s.png", "mime_type": "image/png", "part_count": 2, "size_bytes": 10})
    wait_for(lambda: "small" in states)
    assert "big" not in states
    page.send({"type": "FileTransferPart", "source_component_uuid": uuid, "transfer_uuid": "small",
               "part_index": 0, "content": b"x" * 4096})
    wait_for(lambda: "small" not in states)  # it sent more than it declared: forgotten


def test_a_scene_that_does_not_load_releases_the_port(tmp_path):
    from conftest import scene_copy

    from workbench.psml import PSMLError

    d = scene_copy(tmp_path)
    (d / "scene.toml").write_text((d / "scene.toml").read_text().replace("blur_sigma = 3.0", "blur_sigma = nan"))
    port = free_port()
    with pytest.raises(PSMLError, match="blur_sigma"):
        Workbench(d, port=port)
    wb = Workbench(DATASETS / "three_blocks", port=port)  # the port is free again
    assert wb.server.get_port() == port
    wb.close()


def test_crafted_pointer_events_and_properties_cannot_put_html_in_the_page(wb, page, tmp_path):
    wb.open_scene("three_blocks")
    evil = "<img src=x onerror=alert(1)>"
    wb.panels._paint_msg.content = ""
    page.send({"type": "ScenePointerMessage", "event_type": "click", "ray_origin": [evil, 0, 0],
               "ray_direction": [0, 0, 1], "screen_pos": [[0.5, 0.5]], "modifier": "shift"})  # fmt: skip
    # viser itself converts the ray to floats and drops the connection: no callback, no message
    from websockets.exceptions import ConnectionClosed

    def closed():
        try:
            page.ws.recv(timeout=0.1)
        except ConnectionClosed:
            return True
        except TimeoutError:
            pass
        return False

    wait_for(closed)
    assert wb.panels._paint_msg.content == ""
    page = PageClient(wb.server.get_port())  # the server goes on for everyone else
    page.ws.recv(timeout=10)
    page.send({"type": "ScenePointerMessage", "event_type": "click", "ray_origin": [0, 0, float("nan")],
               "ray_direction": [0, 0, 1], "screen_pos": [[0.5, 0.5]], "modifier": "shift"})  # fmt: skip
    assert wait_for(lambda: wb.panels._paint_msg.content) == "**Not painted**: ray origin must be 3 finite numbers"
    assert wb.brush.targets() is None  # nothing painted
    # a properties value quoted back in a parse error arrives fenced, as code
    name = wb.objective.params.names[0]
    wb.panels._param_msg.content = ""
    upload(page, wb.panels._upload_buttons["properties"], "p.properties", f"{name} = {evil}\n".encode())
    msg = wait_for(lambda: wb.panels._param_msg.content)
    assert evil in msg and msg.startswith("```") and msg.rstrip().endswith("```") and msg.count("```") == 2
    page.close()


def upload(page, handle, name: str, content: bytes) -> None:
    """What the page sends for a one-part upload."""
    uuid, t = handle._impl.uuid, f"t-{name}"
    page.send({"type": "FileTransferStartUpload", "source_component_uuid": uuid, "transfer_uuid": t,
               "filename": name, "mime_type": "text/plain", "part_count": 1, "size_bytes": len(content)})  # fmt: skip
    page.send({"type": "FileTransferPart", "source_component_uuid": uuid, "transfer_uuid": t, "part_index": 0,
               "content": content})  # fmt: skip


def test_a_slider_value_that_changes_nothing_keeps_the_step_going(wb, page):
    wb.reset()
    wb.step()
    stepper = wb.fitter._stepper
    assert stepper is not None
    # the page sending the value the server holds: viser itself then calls nothing, so call the
    # callback as its pool would, for a value that changes no θ (an echo, or a fixed parameter)
    import viser

    client = next(iter(wb.server.get_clients().values()))
    wb.panels._slider_moved(viser.GuiEvent(client=client, client_id=client.client_id, target=wb.panels._sliders[0]))
    assert wb.fitter._stepper is stepper  # gd keeps its state for the next Step
    moved = float(wb.theta[0]) * 0.99
    page.update(wb.panels._sliders[0], moved)
    wait_for(lambda: wb.theta[0] == moved)
    assert wb.fitter._stepper is None  # a real move starts the next Step afresh


def _page_text(page, seconds: float = 3.0) -> str:
    """Everything the server sends a page for ``seconds``, decoded (viser's zstd-compressed
    msgpack windows) and joined; fails if the server drops the connection meanwhile."""
    import msgspec
    import zstandard

    texts, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = page.ws.recv(timeout=0.3)
        except TimeoutError:
            continue
        n, c = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
        inner = zstandard.ZstdDecompressor().decompress(data[16:16 + c], max_output_size=n)
        texts.append(repr(msgspec.msgpack.decode(inner)))
    return "".join(texts)


def test_a_file_name_that_is_not_utf8_under_the_root_leaves_the_page_working(tmp_path):
    """A scene folder and a stored classifier whose names are not UTF-8 (os.fsdecode's
    surrogates): msgpack refused the scene list, viser dropped the page (code 1011) on every
    reconnect and the page never showed its controls. Now they are listed as \\udce9, the page
    stays connected, and the listed name opens that scene."""
    import os
    import shutil

    from conftest import scene_copy

    root = tmp_path / "root"
    root.mkdir()
    bad = os.fsdecode(b"caf\xe9")
    shutil.copytree(scene_copy(tmp_path), root / bad)
    (root / os.fsdecode(b"m\xe9.joblib")).write_bytes(b"not opened by listing it")
    wb = Workbench(DATASETS / "three_blocks", port=free_port(), root=root)
    try:
        page = PageClient(wb.server.get_port())
        text = _page_text(page)  # raises ConnectionClosed if the server drops the page
        assert "caf\\\\udce9" in text and "m\\\\udce9.joblib" in text  # repr doubles the backslash
        assert "caf\\udce9" in wb.panels._scene.options and "m\\udce9.joblib" in wb.stored_classifiers()
        page.update(wb.panels._scene, "caf\\udce9")
        wait_for(lambda: wb.panels._scene.value == "caf\\udce9")
        page.update(wb.panels.buttons["Open scene"], True)
        wait_for(lambda: str(wb.scene.path) == str(root / bad / "scene.toml"))
        assert "udce9" in _page_text(page, 1.5)  # the opened scene's path, shown escaped
        page.close()
    finally:
        wb.close()
