"""Replay viewer (dashboards/): recording validation, the CLI's error handling, and what a user sees in a
real browser (Debian's chromium driven by Playwright; skipped with a reason when it is not installed).

The viser server runs inside the test process, so its scene and GUI state are read directly; the browser
side is read through viser's client test hooks (``window.__viserSceneTree``, ``window.__viserMutable``),
renders (``client.get_render``) and screenshots.
"""

from __future__ import annotations

import colorsys
import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import pytest
from omegaconf import OmegaConf

from dashboards.recording import (
    ARRAY_KEYS,
    RecordingError,
    find_recordings,
    load_recording,
    write_recording,
)
from dashboards.scene import AGENT_COLORS, AGENT_H
from dashboards.synthetic import synthetic_episode, write_synthetic
from dashboards.viewer import ReplayViewer, export_html, index_recordings, main, make_server
from formation import make_env

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]
KEY0 = ("dense", 0, 0)


# -- recordings: round trip and validation ---------------------------------------------------------------


def test_write_then_load_round_trip(tmp_path: Path) -> None:
    arrays, meta = synthetic_episode(num_steps=30, num_agents=3, num_obstacles=4, seed=3, episode=7)
    path = write_recording(tmp_path / "sub" / "ep.npz", meta=meta, **arrays)
    rec = load_recording(path)
    assert (rec.num_steps, rec.num_agents, rec.num_obstacles) == (30, 3, 4)
    for key in ARRAY_KEYS:
        np.testing.assert_array_equal(getattr(rec, key), arrays[key])
    assert rec.agent_pos.dtype == np.float32 and rec.obstacle_static.dtype == np.bool_
    assert rec.meta == json.loads(json.dumps(meta))
    with np.load(path, allow_pickle=False) as npz:  # plain data, no pickle
        assert npz["meta"].dtype.kind == "U" and npz["meta"].ndim == 0
    assert [p.name for p in tmp_path.rglob("*")] == ["sub", "ep.npz"]  # no temp file left behind
    mask = os.umask(0o022)
    try:  # readable as any file the run writes (mkstemp's 0o600 kept it from collaborators)
        again = write_recording(tmp_path / "shared.npz", meta=meta, **arrays)
        assert again.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(mask)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _save(path: Path, arrays: dict[str, Any], meta: Any) -> Path:
    payload = dict(arrays)
    payload["meta"] = np.array(meta if isinstance(meta, str) else json.dumps(meta))
    np.savez(path, **payload)
    return path


def _bad_cases() -> dict[str, tuple[Callable[[Path, dict[str, Any], dict[str, Any]], Path], str]]:
    def trunc(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        _save(p, a, m)
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
        return p

    def missing_key(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        a.pop("goals")
        return _save(p, a, m)

    def bad_dtype(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        a["obstacle_static"] = a["obstacle_static"].astype(np.float32) + 0.5
        return _save(p, a, m)

    def bad_shape(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        a["agent_vel"] = a["agent_vel"][:-1]
        return _save(p, a, m)

    def nan(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        a["agent_pos"][3, 1, 0] = np.nan
        return _save(p, a, m)

    def bad_json(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        return _save(p, a, "{not json")

    def meta_key(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        m.pop("dt")
        return _save(p, a, m)

    def outcome(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        m["outcome"] = "won"
        return _save(p, a, m)

    def collision(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        m["collision"] = {"step": 3, "agent": 9, "other_kind": "agent", "other": 0}
        return _save(p, a, m)

    def pickled(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        a["goals"] = np.array([{"x": 1}], dtype=object)
        np.savez(p, meta=np.array(json.dumps(m)), **a)
        return p

    def not_npz(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        p.write_text("agent_pos,agent_vel\n1,2\n")
        return p

    def npy(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        with open(p, "wb") as fh:
            np.save(fh, a["agent_pos"])
        return p

    def corrupt(p: Path, a: dict[str, Any], m: dict[str, Any]) -> Path:
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(json.dumps(m)), **a)
        raw = bytearray(buf.getvalue())
        with zipfile.ZipFile(io.BytesIO(bytes(raw))) as z:
            info = z.getinfo("agent_pos.npy")
        start = info.header_offset + 30 + len(info.filename) + 40
        raw[start : start + 64] = bytes(64)
        p.write_bytes(bytes(raw))
        return p

    return {
        "missing file": (lambda p, a, m: p, "no such file"),
        "truncated": (trunc, "truncated"),
        "not an npz": (not_npz, "not an .npz"),
        "single npy": (npy, ".npy"),
        "corrupt member": (corrupt, "unreadable or truncated .npz"),
        "missing array": (missing_key, "goals"),
        "wrong dtype": (bad_dtype, "obstacle_static"),
        "shape mismatch": (bad_shape, "agent_vel"),
        "NaN position": (nan, "agent_pos"),
        "meta not JSON": (bad_json, "JSON"),
        "meta key missing": (meta_key, "dt"),
        "bad outcome": (outcome, "outcome"),
        "collision out of range": (collision, "collision.agent"),
        "object array": (pickled, "pickle"),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_load_recording_errors_are_one_line(tmp_path: Path, case: str) -> None:
    make, needle = _bad_cases()[case]
    arrays, meta = synthetic_episode(num_steps=10, num_agents=2, num_obstacles=2)
    path = make(tmp_path / "bad.npz", {k: v.copy() for k, v in arrays.items()}, dict(meta))
    with pytest.raises(RecordingError) as info:
        load_recording(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    assert needle.lower() in msg.lower(), msg


def test_write_recording_refuses_invalid_and_writes_nothing(tmp_path: Path) -> None:
    arrays, meta = synthetic_episode(num_steps=10, num_agents=2, num_obstacles=2)
    bad = dict(arrays, goals=arrays["goals"][:1])
    with pytest.raises(RecordingError, match="goals"):
        write_recording(tmp_path / "x.npz", meta=meta, **bad)
    with pytest.raises(RecordingError, match="outcome"):
        write_recording(tmp_path / "x.npz", meta=dict(meta, outcome="draw"), **arrays)
    assert list(tmp_path.iterdir()) == []


def test_index_groups_methods_by_episode_seed(tmp_path: Path) -> None:
    for method in ("mappo", "orca_f"):
        for ep in (0, 1):
            write_synthetic(tmp_path / method / f"e{ep}.npz", num_steps=5, seed=ep, episode=ep, method=method)
    (tmp_path / "mappo" / "broken.npz").write_bytes(b"PK\x03\x04 broken")
    warnings: list[str] = []
    groups = index_recordings(find_recordings(tmp_path), warn=warnings.append)
    assert list(groups) == [("dense", 0, 0), ("dense", 1, 1)]
    assert [e.label for e in groups[("dense", 0, 0)]] == ["mappo", "orca_f"]
    assert len(warnings) == 1 and "broken.npz" in warnings[0]


def test_scene_edge_cases_without_browser(tmp_path: Path) -> None:
    """One agent, no obstacles; obstacles missing (NaN) at some steps are hidden, not misplaced."""
    from dashboards.viewer import build_scenes, stop_server

    lone = load_recording(write_synthetic(tmp_path / "lone.npz", num_steps=12, num_agents=1, num_obstacles=0))
    arrays, meta = synthetic_episode(num_steps=12, num_agents=2, num_obstacles=3, num_static=1)
    arrays["obstacle_pos"][5:8, 1] = np.nan
    gaps = load_recording(write_recording(tmp_path / "gaps.npz", meta=meta, **arrays))
    server = make_server("127.0.0.1", 0)
    try:
        (a,) = build_scenes(server.scene, [lone], ["lone"], "single")
        assert a.formation is None and not a.obstacles and not a.keyframes
        assert a.set_step(99) == 12
        (b,) = build_scenes(server.scene, [gaps], ["gaps"], "single", prefix="/other")
        b.set_step(6)
        assert not b.obstacles[1].visible and b.obstacles[0].visible
        b.set_step(9)
        assert b.obstacles[1].visible
        np.testing.assert_allclose(b.obstacles[1].position[:2], gaps.obstacle_pos[9, 1], atol=1e-6)
    finally:
        stop_server(server)


# -- command line: one line on stderr, exit status 2 ------------------------------------------------------


def test_cli_errors_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = write_synthetic(tmp_path / "good.npz", num_steps=5)
    (tmp_path / "bad.npz").write_bytes(good.read_bytes()[:200])
    empty = tmp_path / "empty"
    empty.mkdir()
    failed = tmp_path / "failed"  # what Hydra leaves of a refused run: its log only
    failed.mkdir()
    (failed / "run.log").write_text("")
    unrecorded = tmp_path / "unrecorded"  # a run made with eval.record=0: its results, no episodes
    (unrecorded / ".hydra").mkdir(parents=True)
    (unrecorded / ".hydra" / "config.yaml").write_text("eval:\n  record: 0\n")
    (unrecorded / "results.json").write_text("{}")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cases = {
            "missing": ([str(tmp_path / "nope.npz")], "no such file"),
            "truncated": ([str(tmp_path / "bad.npz")], "truncated"),
            "empty folder": ([str(empty)], "no recordings"),
            "a failed run's folder": ([str(failed)], "a run that failed or was refused; its error was printed"),
            "a run without recordings": ([str(unrecorded)], "made with eval.record=0: run again with eval.record="),
            "port in use": ([str(good), "--port", str(port)], "already in use (choose another with --port)"),
            "unknown method": ([str(good), "--method", "zzz"], "zzz"),
        }
        for name, (argv, needle) in cases.items():
            assert main(argv) == 2, name
            out, err = capsys.readouterr()
            assert err.count("\n") == 1 and err.startswith("viewer: error:") and needle in err, (name, err)
            assert "Traceback" not in err + out


def test_cli_picks_the_scenario_of_a_multirun(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A multirun holds episode 3 of several scenarios; --scenario picks one (the first, dense, always won)."""
    for scenario in ("dense", "medium"):
        write_synthetic(tmp_path / "runs" / scenario / "ep.npz", num_steps=5, episode=3, scenario=scenario)
    from dashboards.recording import find_recordings
    from dashboards.viewer import _pick, index_recordings

    groups = index_recordings(find_recordings(tmp_path / "runs"))
    assert _pick(groups, 3, None)[0] == "dense" and _pick(groups, 3, None, "medium")[0] == "medium"
    out = tmp_path / "medium.html"
    assert main([str(tmp_path / "runs"), "--export", str(out), "--scenario", "medium", "--episode", "3"]) == 0
    assert out.is_file()
    capsys.readouterr()
    assert main([str(tmp_path / "runs"), "--export", str(out), "--scenario", "sparse"]) == 2
    assert "no recording with scenario=sparse (scenarios here: dense, medium)" in capsys.readouterr().err
    assert main([str(tmp_path / "runs"), "--export", str(out), "--scenario", "medium", "--episode", "7"]) == 2
    assert "no recording with scenario=medium, episode=7 (scenarios here: dense, medium; episodes: 3; seeds: 0)" \
        in capsys.readouterr().err  # what there is to ask for instead


def test_cli_export_writes_a_standalone_html(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for method in ("a", "b"):
        write_synthetic(tmp_path / "runs" / f"{method}.npz", num_steps=20, method=method)
    out = tmp_path / "out" / "ep.html"
    assert main([str(tmp_path / "runs"), "--export", str(out), "--compare", "side", "--method", "b"]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed and "b · dense episode 0 (seed 0) · success at" in printed  # which one it wrote
    html = out.read_text()
    assert out.stat().st_mode & 0o777 == 0o666 & ~_umask()  # not mkstemp's 0o600
    assert html.startswith("<!doctype html>") and "__VISER_EMBED_DATA__" in html
    assert "<script src=" not in html and '<link rel="stylesheet"' not in html  # nothing to fetch


@pytest.mark.parametrize(("args", "shown"), [([], ["a"]), (["--method", "b"], ["b"]),
                                             (["--method", "b", "--compare", "side"], ["b", "a"])])
def test_cli_export_shows_the_method_asked_for_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], shown: list[str]
) -> None:
    """--method picks the exported recording (single) or the first panel (side), from the recordings' own data."""
    import dashboards.viewer as viewer_module

    for method in ("a", "b"):
        write_synthetic(tmp_path / "runs" / f"{method}.npz", num_steps=20, method=method)
    got: dict[str, Any] = {}

    def capture(recs: list[Any], out: str, labels: list[str], mode: str, keyframes: int) -> Path:
        got.update(labels=labels, methods=[r.method for r in recs], mode=mode)
        return Path(out)

    monkeypatch.setattr(viewer_module, "export_html", capture)
    (tmp_path / "x.html").write_text("")
    assert main([str(tmp_path / "runs"), "--export", str(tmp_path / "x.html"), *args]) == 0
    assert got["labels"] == shown and got["methods"] == shown


def test_cli_subprocess_malformed_file_no_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04" + os.urandom(300))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-m", "dashboards.viewer", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "bad.npz" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


# -- browser helpers -----------------------------------------------------------------------------------


class PageLog:
    def __init__(self) -> None:
        self.errors: list[str] = []
        self.urls: list[str] = []

    def attach(self, page: Any) -> None:
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on("console", lambda m: self.errors.append(f"console: {m.text}") if m.type == "error" else None)
        page.on("request", lambda r: self.urls.append(r.url))
        page.on("websocket", lambda ws: self.urls.append(ws.url))

    def assert_clean(self) -> None:
        assert not self.errors, self.errors
        outside = []
        for url in self.urls:
            u = urlparse(url)
            if u.scheme in ("data", "blob", "about", "file"):
                continue
            if u.hostname not in ("127.0.0.1", "localhost", "::1"):
                outside.append(url)
        assert not outside, f"requests leaving localhost: {outside}"
        assert self.urls, "no requests seen at all"


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is not installed (Debian package 'chromium'; see .ci/install-browser.sh)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright (python) is not installed")
    pw = sync_playwright().start()
    try:
        ctx = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
    except Exception as err:
        pw.stop()
        pytest.skip(f"chromium did not start: {err}")
    yield ctx
    ctx.close()
    pw.stop()


@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("recs")
    kw: dict[str, Any] = dict(num_steps=80, num_agents=3, num_obstacles=5, num_static=2)
    write_synthetic(d / "run_alpha" / "ep0.npz", seed=0, episode=0, method="alpha", **kw)
    write_synthetic(d / "run_beta" / "ep0.npz", seed=0, episode=0, method="beta", wobble=0.4, collide_at=60, **kw)
    write_synthetic(d / "run_gamma" / "ep0.npz", seed=0, episode=0, method="gamma", wobble=0.2, **kw)
    write_synthetic(d / "run_alpha" / "ep1.npz", seed=1, episode=1, method="alpha", **kw)
    return d


@pytest.fixture(scope="module")
def viewer(rec_dir: Path) -> Iterator[ReplayViewer]:
    server = make_server("127.0.0.1", 0)
    v = ReplayViewer(server, index_recordings(find_recordings(rec_dir)))
    yield v
    v.close()
    server.stop()


def _open(browser: Any, url: str) -> tuple[Any, PageLog]:
    page = browser.new_page()
    log = PageLog()
    log.attach(page)
    page.goto(url)
    return page, log


def _wait_nodes(page: Any, names: list[str], timeout: float = 20.0) -> None:
    page.wait_for_function(
        "(names) => window.__viserSceneTree && names.every(n => n in window.__viserSceneTree.getState())",
        arg=names,
        timeout=timeout * 1000,
        polling=100,
    )


def _wait_positions(page: Any, expected: dict[str, np.ndarray], timeout: float = 10.0) -> None:
    """Wait until the browser's scene nodes sit at ``expected`` world positions."""
    exp = {k: [float(x) for x in v] for k, v in expected.items()}
    try:
        page.wait_for_function(
            """(exp) => { const d = window.__viserMutable && window.__viserMutable.nodePoseData;
                 if (!d) return false;
                 return Object.entries(exp).every(([n, p]) => d[n] && d[n].position &&
                   p.every((v, i) => Math.abs(d[n].position[i] - v) < 1e-3)); }""",
            arg=exp,
            timeout=timeout * 1000,
            polling=100,
        )
    except Exception:
        got = page.evaluate(
            "(names) => names.map(n => (window.__viserMutable.nodePoseData[n] || {}).position || null)",
            list(exp),
        )
        raise AssertionError(f"browser positions {got} != recorded {list(exp.values())}") from None


def _agent_xyz(viewer: ReplayViewer, step: int, scene: int = 0) -> dict[str, np.ndarray]:
    sc = viewer.scenes[scene]
    t = min(step, sc.rec.num_steps)
    return {
        f"{sc.prefix}/agents/a{i}": np.array([*(sc.rec.agent_pos[t, i] + sc.origin), AGENT_H / 2])
        for i in range(sc.rec.num_agents)
    }


def _hue_matches(pixel: np.ndarray, rgb: tuple[int, int, int], tol_deg: float = 20.0) -> bool:
    h1, _, s1 = colorsys.rgb_to_hls(*(np.asarray(pixel[:3], float) / 255))
    h2, _, _ = colorsys.rgb_to_hls(*(np.asarray(rgb, float) / 255))
    diff = abs(h1 - h2) * 360
    return s1 > 0.25 and min(diff, 360 - diff) < tol_deg


def _patch(img: np.ndarray, u: float, v: float, r: int = 1) -> np.ndarray:
    iu, iv = int(round(u)), int(round(v))
    return np.median(img[iv - r : iv + r + 1, iu - r : iu + r + 1, :3].reshape(-1, 3), axis=0)


def _poll(fn: Callable[[], bool], timeout: float, interval: float = 0.25) -> bool:
    end = time.monotonic() + timeout
    while True:
        if fn():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(interval)


def _client_for(viewer: ReplayViewer, before: set[int]) -> Any:
    assert _poll(lambda: set(viewer.server.get_clients()) - before != set(), 20), "the page did not connect"
    cid = sorted(set(viewer.server.get_clients()) - before)[0]
    return viewer.server.get_clients()[cid]


@pytest.fixture(scope="module")
def tab(browser: Any, viewer: ReplayViewer) -> Iterator[tuple[Any, PageLog, Any]]:
    before = set(viewer.server.get_clients())
    page, log = _open(browser, f"http://127.0.0.1:{viewer.server.get_port()}/")
    client = _client_for(viewer, before)
    yield page, log, client
    page.close()


# -- browser: the live viewer ---------------------------------------------------------------------------


def test_page_connects_and_renders_agents_at_recorded_places(viewer: ReplayViewer, tab: Any) -> None:
    page, log, client = tab
    viewer.select(KEY0, "alpha", "single")
    viewer.set_step(0)
    page.get_by_text("Connected").wait_for(timeout=20000)
    _wait_nodes(page, ["/episode/m0/agents/a0", "/episode/m0/obstacles/d0", "/episode/m0/tracks"])
    rec = viewer.scenes[0].rec
    _wait_positions(page, _agent_xyz(viewer, 0))
    _assert_agents_drawn(page, rec.agent_pos[0])
    log.assert_clean()


def test_slider_moves_agents_to_recorded_positions(viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    viewer.select(KEY0, "alpha", "single")
    rec = viewer.scenes[0].rec
    # From the page, as a user would: keyboard on the slider, then typing into its number box.
    thumb = page.get_by_role("slider").first
    thumb.press("End")
    assert _poll(lambda: viewer.step == rec.num_steps, 10), f"slider value is {viewer.step}"
    _wait_positions(page, _agent_xyz(viewer, rec.num_steps))
    thumb.press("Home")
    for _ in range(3):
        thumb.press("ArrowRight")
    assert _poll(lambda: viewer.step == 3, 10), f"slider value is {viewer.step}"
    _wait_positions(page, _agent_xyz(viewer, 3))
    box = _step_box(page)
    box.fill("37")
    box.press("Enter")
    assert _poll(lambda: viewer.step == 37, 10), f"slider value is {viewer.step}"
    for i, h in enumerate(viewer.scenes[0].agents):  # server-side scene nodes
        np.testing.assert_allclose(h.position[:2], rec.agent_pos[37, i], atol=1e-5)
    _wait_positions(page, _agent_xyz(viewer, 37))
    # And from the server-side handle (what the keyboard / drag ends up setting).
    viewer.step_slider.value = 12
    _wait_positions(page, _agent_xyz(viewer, 12))
    assert _poll(lambda: _step_box(page).input_value() == "12", 5)
    assert viewer.time_txt.value.startswith(f"{12 * rec.dt:.2f} s")
    log.assert_clean()


def test_play_advances_time_and_pause_stops(viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    viewer.select(KEY0, "alpha", "single")
    viewer.set_step(0)
    viewer.speed_dd.value = "4x"
    t0 = viewer.time_txt.value
    page.get_by_role("button", name="Play").click()
    assert _poll(lambda: viewer.step >= 10, 10), "play did not advance"
    assert viewer.playing and viewer.time_txt.value != t0
    page.get_by_role("button", name="Pause").click()
    assert _poll(lambda: not viewer.playing, 5)
    stopped = viewer.step
    time.sleep(0.4)
    assert viewer.step == stopped
    _wait_positions(page, _agent_xyz(viewer, stopped))
    viewer.speed_dd.value = "1x"
    log.assert_clean()


def test_layer_toggle_hides_tracks(viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    viewer.select(KEY0, "alpha", "single")
    _wait_nodes(page, ["/episode/m0/tracks"])
    js = "() => window.__viserSceneTree.getState()['/episode/m0/tracks'].effectiveVisibility"
    page.wait_for_function(f"() => ({js[6:]}) === true", timeout=5000, polling=100)
    page.get_by_label("Obstacle tracks").click()
    assert _poll(lambda: viewer.layers["tracks"] is False, 5)
    assert all(not h.visible for h in viewer.scenes[0].layers["tracks"])
    page.wait_for_function(f"() => ({js[6:]}) === false", timeout=5000, polling=100)
    page.get_by_label("Obstacle tracks").click()
    page.wait_for_function(f"() => ({js[6:]}) === true", timeout=5000, polling=100)
    log.assert_clean()


def test_two_tabs_show_the_same_state(browser: Any, viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    page2, log2 = _open(browser, f"http://127.0.0.1:{viewer.server.get_port()}/")
    try:
        _wait_nodes(page2, ["/episode/m0/agents/a0"])
        viewer.set_step(51)
        for p in (page, page2):
            _wait_positions(p, _agent_xyz(viewer, 51))
            assert _poll(lambda p=p: _step_box(p).input_value() == "51", 5)
        assert len(viewer.server.get_clients()) >= 2
        log2.assert_clean()
    finally:
        page2.close()
    log.assert_clean()


def test_compare_methods_side_by_side_and_overlay(viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    assert list(viewer.method_dd.options) == ["alpha", "beta", "gamma"]
    viewer.select(KEY0, "beta", "single")
    # The compare picker, used from the page.
    row = "xpath=//label[normalize-space()='{}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    page.locator(row.format("Compare")).first.click()
    page.get_by_role("option", name="side by side").click()
    assert _poll(lambda: len(viewer.scenes) == 3, 10), "choosing 'side by side' in the page did nothing"
    assert [s.rec.method for s in viewer.scenes] == ["beta", "alpha", "gamma"]
    assert viewer.scenes[1].origin[0] == pytest.approx(22.0)
    viewer.set_step(20)
    _wait_positions(page, {**_agent_xyz(viewer, 20, 0), **_agent_xyz(viewer, 20, 1)})
    assert "| alpha |" in viewer.compare_md.content and "`#" not in viewer.compare_md.content  # titled fields
    viewer.select(KEY0, "alpha", "overlay")
    assert [s.rec.method for s in viewer.scenes] == ["alpha", "beta", "gamma"]
    assert all(s.origin[0] == 0 for s in viewer.scenes)
    assert viewer.scenes[1].obstacles  # beta's obstacle 0 differs (its collision): drawn too
    assert not viewer.scenes[2].obstacles  # same seed, same obstacles: drawn once
    # overlaid, colour is all that tells the methods apart: the table gives each method's colour chip
    assert viewer.scenes[1].color != viewer.scenes[0].color
    assert "| `#{:02x}{:02x}{:02x}` beta |".format(*viewer.scenes[1].color) in viewer.compare_md.content
    viewer.set_step(20)
    _wait_positions(page, {**_agent_xyz(viewer, 20, 0), **_agent_xyz(viewer, 20, 1)})
    viewer.select(KEY0, "alpha", "single")
    log.assert_clean()


def test_collision_highlights_the_pair(viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    viewer.select(KEY0, "beta", "single")
    sc = viewer.scenes[0]
    col = sc.rec.collision
    assert col is not None
    viewer.set_step(col["step"] - 1)
    assert not any(h.visible for h in sc.collision_nodes) and viewer.state_txt.value == "running"
    viewer.set_step(col["step"])
    assert all(h.visible for h in sc.collision_nodes) and viewer.state_txt.value == "COLLISION"
    ring_a, ring_b, _ = sc.collision_nodes
    np.testing.assert_allclose(ring_a.position[:2], sc.rec.agent_pos[col["step"], col["agent"]], atol=1e-5)
    np.testing.assert_allclose(ring_b.position[:2], sc.rec.obstacle_pos[col["step"], col["other"]], atol=1e-5)
    page.wait_for_function(
        "() => (window.__viserSceneTree.getState()['/episode/m0/collision/a'] || {}).effectiveVisibility === true",
        polling=100,
    )
    assert "dynamic obstacle 0" in viewer.collision_txt.value
    viewer.select(KEY0, "alpha", "single")
    log.assert_clean()


def test_long_episode_replays_smoothly(tmp_path: Path, viewer: ReplayViewer, tab: Any) -> None:
    page, log, _ = tab
    path = write_synthetic(tmp_path / "long.npz", num_steps=600, num_agents=5, num_obstacles=25, seed=5, episode=5)
    viewer.add_groups(index_recordings(find_recordings(path)))
    assert "dense | episode 5 | seed 5" in viewer.episode_dd.options
    t0 = time.perf_counter()
    viewer.select(("dense", 5, 5), "synthetic", "single")
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for t in range(601):
        viewer.set_step(t)
    per_step_ms = (time.perf_counter() - t0) / 601 * 1e3
    assert build_s < 3.0, f"building the scene took {build_s:.2f} s"
    assert per_step_ms < 33.0, f"{per_step_ms:.2f} ms per step (30 steps/s needs < 33 ms)"
    _wait_positions(page, _agent_xyz(viewer, 600), timeout=15)
    names = [
        f"/episode/m0/obstacles/{'s' if s else 'd'}{j}" for j, s in enumerate(viewer.scenes[0].rec.obstacle_static)
    ]
    assert len(names) == 25
    _wait_nodes(page, names)
    print(f"\n600-step/25-obstacle episode: build {build_s * 1e3:.0f} ms, {per_step_ms:.2f} ms per step")
    viewer.select(KEY0, "alpha", "single")
    log.assert_clean()


# -- browser: the static export -------------------------------------------------------------------------


def test_static_export_opens_from_file(tmp_path: Path, browser: Any, rec_dir: Path) -> None:
    rec = load_recording(rec_dir / "run_alpha" / "ep0.npz")
    out = export_html([rec], tmp_path / "episode.html")
    html = out.read_text()
    assert "__VISER_EMBED_DATA__" in html and "<script" in html
    page, log = _open(browser, out.as_uri())
    try:
        names = [f"/episode/m0/agents/a{i}" for i in range(rec.num_agents)]
        _wait_nodes(page, names)
        page.wait_for_function(
            "(n) => n.every(k => window.__viserMutable.nodePoseData[k]"
            " && window.__viserMutable.nodePoseData[k].poseUpdateState === 'updated')",
            arg=names,
            polling=100,
        )
        page.keyboard.press("Space")  # pause the playback bar
        time.sleep(0.3)
        shown = page.evaluate("(n) => n.map(k => window.__viserMutable.nodePoseData[k].position)", names)
        xy = np.array(shown)[:, :2]
        err = np.abs(rec.agent_pos - xy[None]).max(axis=(1, 2))
        step = int(err.argmin())
        assert err[step] < 1e-4, "agents are not at any recorded state"
        _assert_agents_drawn(page, rec.agent_pos[step])
        log.assert_clean()
        assert all(urlparse(u).scheme in ("file", "data", "blob") for u in log.urls), log.urls
    finally:
        page.close()


_PROJECT_JS = """(pts) => {
  const m = window.__viserMutable, cam = m.camera, root = m.nodeRefFromName[''];
  cam.updateMatrixWorld(); root.updateMatrixWorld();
  const mul = (e, v) => [0, 1, 2, 3].map(
    r => e[r] * v[0] + e[4 + r] * v[1] + e[8 + r] * v[2] + e[12 + r] * v[3]);
  const rect = m.canvas.getBoundingClientRect();
  return pts.map(p => {
    const w = mul(root.matrixWorld.elements, [p[0], p[1], p[2], 1]);
    const c = mul(cam.projectionMatrix.elements, mul(cam.matrixWorldInverse.elements, w));
    return [rect.left + (c[0] / c[3] + 1) / 2 * rect.width, rect.top + (1 - c[1] / c[3]) / 2 * rect.height];
  });
}"""


def _step_box(page: Any) -> Any:
    return page.locator(
        "xpath=//label[normalize-space()='Step']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        "//input[contains(@class,'mantine-NumberInput-input')]"
    )


def _assert_agents_drawn(page: Any, xy: np.ndarray, timeout: float = 15.0) -> None:
    """A screenshot shows each agent's colour where the recording puts it (page camera projection): at its centre
    or 4 px beside it (an agent's disc is about 30 px wide here, its neighbours some 60 px away; a line or label
    drawn across the centre: the centre-only check failed 2 of 5 runs in session 33, agent 0 light grey there while
    agents 1 and 2 matched)."""
    pts = [[float(x), float(y), AGENT_H] for x, y in xy]
    seen: list[Any] = []
    around = [(0, 0), (4, 0), (-4, 0), (0, 4), (0, -4)]

    def drawn() -> bool:
        uv = page.evaluate(_PROJECT_JS, pts)
        img = _screenshot(page)
        seen[:] = [(i, (round(u), round(v)), _patch(img, u, v).tolist()) for i, (u, v) in enumerate(uv)]
        return all(any(_hue_matches(_patch(img, u + du, v + dv), AGENT_COLORS[i]) for du, dv in around)
                   for i, (u, v) in enumerate(uv))

    assert _poll(drawn, timeout=timeout, interval=0.5), f"agent colours not at their places: {seen}"


def _screenshot(page: Any) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))


# -- live view ------------------------------------------------------------------------------------------


def test_live_view_is_cheap_and_never_raises_without_a_browser(capsys: pytest.CaptureFixture[str]) -> None:
    from dashboards.live import LiveView

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        live = LiveView(taken)  # a taken port falls back to a free one instead of failing the run
    said = capsys.readouterr().err  # naming run.py's setting (it said --port, the viewer's option)
    assert f"port {taken} on 127.0.0.1 is already in use (choose another with viewer.port=)" in said
    bad = LiveView(-5)  # it blamed the host ("cannot listen on host '127.0.0.1': Servname not supported")
    bad.close()
    assert "viewer.port=-5: a port is a number from 0 (any free port) to 65535; using a free port" in \
        capsys.readouterr().err
    try:
        assert live.port != taken
        a, o = np.zeros((4, 2), np.float32), np.zeros((25, 2), np.float32)
        s, g = np.zeros(25, bool), np.ones((4, 2), np.float32)
        t0 = time.perf_counter()
        for _ in range(20000):
            live.push_frame(a, o, s, g)
        per_call_us = (time.perf_counter() - t0) / 20000 * 1e6
        assert per_call_us < 5.0, f"push_frame costs {per_call_us:.2f} us with no browser"
        assert live.frames_dropped == 20000 and live.frames_drawn == 0
        live._has_clients = True  # garbage while "connected" is dropped with a warning, not raised
        live.push_frame("garbage", None, 3, {})
        live.push_metrics("x", None, [])  # type: ignore[arg-type]
        live._has_clients = False
    finally:
        live.close()
    live.close()
    live.push_frame(a, o, s, g)
    live.push_metrics(1, 2.0, 0.5)


def test_live_view_draws_the_world_and_the_chart(browser: Any) -> None:
    from dashboards.live import LiveView

    live = LiveView(0)
    page, log = _open(browser, live.url)
    try:
        assert _poll(lambda: live._has_clients, 20), "the page did not connect"
        agents = np.array([[-5.0, -5.0], [0.0, -6.0], [-6.0, 0.0]], np.float32)
        obstacles = np.array([[3.0, 3.0], [5.0, -5.0]], np.float32)
        js = """() => { const t = window.__viserSceneTree, s = t && t.getState()['/live/agents'];
                        return s ? Array.from(s.message.props.batched_positions) : null; }"""

        def drawn() -> bool:
            live.push_frame(agents, obstacles, np.array([False, True]), agents + 1.0)
            got = page.evaluate(js)
            return got is not None and np.allclose(np.array(got).reshape(-1, 3)[:, :2], agents, atol=1e-4)

        assert _poll(drawn, 20, interval=0.1), "pushed agent positions never reached the browser"
        _assert_agents_drawn(page, agents)
        for i in range(20):
            live.push_metrics(i, 0.1 * i, i / 20)
        page.wait_for_function(
            "() => { const u = window.__viserTestpoints && window.__viserTestpoints.uplots;"
            " return !!u && Object.values(u).some(c => c.chart.data[0].length === 20); }",
            timeout=10000,
            polling=100,
        )
        assert live.chart is not None and live.chart.data[1][-1] == pytest.approx(1.9)
        log.assert_clean()
    finally:
        page.close()
        live.close()


def test_more_keyframes_than_the_slider_had_and_the_longest_recordings_clock(tmp_path: Path) -> None:
    """--keyframes 13 raised viser's ValueError (the slider stopped at 12); with two recordings the time line
    froze at the first one's end while the slider ran on to the longer one's."""
    write_synthetic(tmp_path / "a.npz", num_steps=10, method="a")
    write_synthetic(tmp_path / "b.npz", num_steps=30, method="b")
    server = make_server("127.0.0.1", 0)
    try:
        v = ReplayViewer(server, index_recordings(find_recordings(tmp_path)), initial_mode="overlay", keyframes=13)
        assert v.keyframes_slider.value == 13
        v.set_step(25)
        assert "(step 25)" in v.time_txt.value and v.state_txt.value.startswith("a: ended")  # a ended, b runs on
        assert v.outcome_txt.value.startswith("a: ") and v.ferr_txt.value.startswith("a: ")  # whose rows they are
        v.close()
    finally:
        server.stop()


def test_a_host_it_cannot_listen_on_is_one_line_even_on_port_0() -> None:
    """Port 0 skipped the host check; viser then retried the bind a thousand times and waited forever."""
    from dashboards.live import LiveView, live_view_for_run
    from dashboards.viewer import ViewerError
    from formation.env.config import ConfigError

    raised: list[BaseException] = []

    def start() -> None:
        try:
            make_server("192.0.2.1", 0)
        except BaseException as err:  # handed to the test's thread
            raised.append(err)

    attempt = threading.Thread(target=start, daemon=True)  # before the fix this waited forever: fail, not hang
    attempt.start()
    attempt.join(20)
    assert not attempt.is_alive(), "make_server on a host it cannot bind did not return"
    assert len(raised) == 1 and isinstance(raised[0], ViewerError) and "cannot listen on 192.0.2.1:0" in str(raised[0])
    with pytest.raises(ViewerError, match=r"cannot listen on 192.0.2.1"):
        LiveView(0, host="192.0.2.1")  # a taken port falls back to a free one; a bad host does not
    cfg = OmegaConf.create({"viewer": {"port": 0, "host": "192.0.2.1"}})
    with pytest.raises(ConfigError, match=r"^viewer.host=192.0.2.1: cannot listen on"):
        live_view_for_run(cfg, make_env("arena", num_envs=1).cfg)


def test_the_live_view_draws_the_runs_world() -> None:
    """run.py and training drew every world with a demo's geometry (0.3 m obstacles, a 10 m field)."""
    from dashboards.live import LiveView

    arena = make_env("arena", num_envs=1).cfg
    live = LiveView.for_env(arena, 0, reward_label=None, x_label="episodes finished")
    try:
        assert (live._agent_radius, live._obstacle_radius) == (arena.agent_radius, arena.obstacle_radius)
        assert (live.field_half, live.bound) == (arena.field_half, arena.bound) == (3.0, 2.85)
        for i in range(3):
            live.push_metrics(i + 1, float("nan"), i / 2)
        live._draw_chart()  # an evaluation's chart: success only, against the episodes finished
        assert live.chart is not None and len(live.chart.data) == 2
        assert "episodes finished **3**" in live.status_md.content and "reward" not in live.status_md.content
    finally:
        live.close()


def test_keyframes_include_the_first_and_the_last_state() -> None:
    """A recording of T steps has T + 1 states; the static export's keyframes end at the last one."""
    from dashboards.scene import keyframe_steps

    assert keyframe_steps(80, 5) == [0, 20, 40, 60, 80]
    assert keyframe_steps(7, 1) == [0] and keyframe_steps(0, 4) == [0] and keyframe_steps(10, 0) == []


def test_the_status_panel_reads_the_step_shown(viewer: ReplayViewer) -> None:
    """Formation error and clearance are the recording's at the slider's step, not its first one."""
    viewer.select(KEY0, "beta", "single")
    rec = viewer.scenes[0].rec
    for t in (0, 37, 60):
        viewer.set_step(t)
        assert viewer.ferr_txt.value == f"{float(rec.formation_error[t]):.3f}"
        assert viewer.clear_txt.value == f"{float(rec.min_clearance[t]):.3f} m"
    assert rec.formation_error[37] != rec.formation_error[0]  # the recording can tell them apart



def test_the_formation_polygon_follows_the_step_shown(viewer: ReplayViewer) -> None:
    """The drawn formation polygon joins the agents where they are at the slider's step."""
    viewer.select(KEY0, "beta", "single")
    scene = viewer.scenes[0]
    for t in (0, 50):
        viewer.set_step(t)
        points = np.asarray(scene.formation.points)  # [segments, 2 ends, xyz]
        np.testing.assert_allclose(points[:, 0, :2], scene.rec.agent_pos[t][scene._order], atol=1e-5)
    assert not np.allclose(scene.rec.agent_pos[0], scene.rec.agent_pos[50])


def test_playback_follows_the_clock_at_the_chosen_speed_and_loops(
    viewer: ReplayViewer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Playback shows the step the recording reached after (wall time x speed): at 2x, 1 s of wall time is 20
    steps of a 0.1 s recording; past the end it starts again with Loop on and stops on the last step with it
    off. The viewer's clock is replaced (only its own), so the playback thread sees the same time as the test."""
    import types

    import dashboards.viewer as viewer_module

    now = [1000.0]
    monkeypatch.setattr(viewer_module, "time", types.SimpleNamespace(monotonic=lambda: now[0], sleep=time.sleep))
    viewer.select(KEY0, "beta", "single")
    dt, end = viewer.scenes[0].rec.dt, viewer.num_steps
    assert dt == pytest.approx(0.1) and end > 40
    viewer.speed_dd.value = "2x"
    viewer.loop_cb.value = True
    try:
        viewer.set_step(0)
        viewer.play()
        now[0] += 1.0
        viewer._tick()
        assert viewer.step == 20
        viewer.speed_dd.value = "0.5x"  # a new speed keeps the step shown and goes on from there
        now[0] += 2.0
        viewer._tick()
        assert viewer.step == 30
        now[0] += (end - 30 + 1) * dt / 0.5  # past the end: looped to the start
        viewer._tick()
        assert viewer.step == 0 and viewer.playing
        viewer.loop_cb.value = False
        now[0] += (end + 5) * dt / 0.5
        viewer._tick()
        assert viewer.step == end and not viewer.playing  # no loop: held on the last state, paused
        viewer.play()  # Play on the last state starts again from the first
        assert viewer.step == 0 and viewer.playing
    finally:
        viewer.pause()
        viewer.speed_dd.value = "1x"
        viewer.loop_cb.value = True


def test_the_camera_stays_top_down_after_a_compare_switch(viewer: ReplayViewer, tab: Any) -> None:
    """Side by side and back to single left the camera tilted and aimed off the field: viser's position setter
    moves look_at by the same offset, so look_at has to be set after it. The served view also keeps the field
    out from under the control panel on the right."""
    from dashboards.scene import field_camera
    from dashboards.viewer import CAMERA_FOV, PANEL, scene_centers

    _, log, client = tab
    viewer.select(KEY0, "alpha", "side by side")
    viewer.select(KEY0, "alpha", "single")
    pos, look = field_camera(scene_centers(viewer.scenes), viewer.scenes[0].rec.field_half, CAMERA_FOV, panel=PANEL)
    assert _poll(lambda: np.allclose(client.camera.look_at, look, atol=1e-3), 5), (client.camera.look_at, look)
    np.testing.assert_allclose(client.camera.position, pos, atol=1e-3)
    assert look[0] > 0.0  # the field's centre sits left of the canvas's centre, beside the panel
    log.assert_clean()


def test_keyframe_changes_remove_cleanly(viewer: ReplayViewer) -> None:
    """Each keyframe's label was a child of its line, so removing both warned 'already removed node' per label."""
    import warnings

    viewer.select(KEY0, "alpha", "single")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for count in (12, 0, 5):
            viewer.keyframes_slider.value = count
            viewer._on_keyframes()
    assert not [w for w in caught if "already removed" in str(w.message)], [str(w.message) for w in caught]
    assert len(viewer.scenes[0].keyframes) == 2 * 5


def test_an_unreadable_recording_clears_the_stage(tmp_path: Path) -> None:
    """Picking an episode whose file cannot be read said so, but left the last episode drawn and playing under the
    new name; now nothing is drawn until a readable one is picked."""
    good = write_synthetic(tmp_path / "run" / "ep0.npz", num_steps=30, seed=0, episode=0, method="alpha")
    bad = write_synthetic(tmp_path / "run" / "ep1.npz", num_steps=30, seed=0, episode=1, method="alpha")
    with zipfile.ZipFile(bad) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["agent_pos.npy"] = members["agent_pos.npy"][:40]  # the header survives, the data does not
    with zipfile.ZipFile(bad, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    server = make_server("127.0.0.1", 0)
    v = ReplayViewer(server, index_recordings(find_recordings(tmp_path / "run")))
    try:
        v.select(("dense", 0, 0), "alpha", "single")
        v.set_step(10)
        assert v.scenes and v.time_txt.value
        v.select(("dense", 1, 0), "alpha", "single")
        assert "Cannot show this recording" in v.file_md.content and "ep1.npz" in v.file_md.content
        assert v.scenes == [] and v.time_txt.value == v.outcome_txt.value == "" and not v.playing
        v.play()
        assert v.step == 0
        v.select(("dense", 0, 0), "alpha", "single")
        assert len(v.scenes) == 1 and v.scenes[0].rec.path == good and v.outcome_txt.value
    finally:
        v.close()
        server.stop()


def test_a_bare_connection_logs_no_traceback(caplog: pytest.LogCaptureFixture) -> None:
    """A port probe (not a websocket) made the websockets library log ~30 lines of traceback; the server goes on."""
    import logging

    server = make_server("127.0.0.1", 0)
    try:
        with caplog.at_level(logging.INFO, logger="websockets.server"):
            probe = socket.create_connection(("127.0.0.1", server.get_port()))
            probe.sendall(b"not http\r\n\r\n")  # what a port scanner or another protocol sends
            time.sleep(0.5)
            probe.close()
            time.sleep(0.5)
        assert not [r for r in caplog.records if "handshake" in r.getMessage()], caplog.text
    finally:
        server.stop()


def test_the_legend_names_every_colour_drawn() -> None:
    import dashboards.scene as scene

    for name in ("DYNAMIC_COLOR", "STATIC_COLOR", "TRACK_COLOR", "KEYFRAME_COLOR", "FORMATION_COLOR",
                 "COLLISION_COLOR", "BOUND_COLOR"):
        assert f"rgb{getattr(scene, name)}" in scene.LEGEND_HTML, name
    assert all(f"rgb{c}" in scene.LEGEND_HTML for c in AGENT_COLORS[:3])
