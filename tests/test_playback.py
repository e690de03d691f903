"""Playback in a real headless Chromium: the exported HTML and the live meshcat server.

Checks WebGL, one scene node per arm and per ghost, the animation length, link world
positions after seeking against Pinocchio's forward kinematics of the recorded q (1e-4 m),
a screenshot that shows the arms, and that nothing outside localhost / file:// is requested.
Skipped only where no Chromium is installed (``.ci/run`` installs Debian's).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pinocchio as pin
import pytest

from cdl_el.app.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium found (apt-get install "
                                                         "chromium)")
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader"]
START, END, FPS, SEEK = 2.0, 8.0, 25.0, 4.4


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("play") / "run"
    assert main(["--duration", "10", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


def expected_positions(run_dir: Path, agent: int, t: float, index: int,
                       agents: list[int]) -> dict:
    """World positions of agent's moving visuals at time t (Pinocchio FK of recorded q),
    with the playback's base offset for the index-th of the drawn ``agents``."""
    from cdl_el.app.playback import base_offset, load_recording

    rec = load_recording(run_dir, agents)
    with np.load(run_dir / "trajectory.npz") as f:
        k = int(np.argmin(np.abs(f["t"] - t)))
        q = f["q"][k, agent - 1]
    arm = next(a for a in rec.arms if a.agent == agent)
    data, gdata = arm.model.createData(), pin.GeometryData(arm.visual_model)
    pin.forwardKinematics(arm.model, data, q)
    pin.updateGeometryPlacements(arm.model, data, arm.visual_model, gdata)
    T0 = base_offset(rec, index)
    return {obj.name: (T0 @ gdata.oMg[i].homogeneous)[:3, 3]
            for i, obj in enumerate(arm.visual_model.geometryObjects) if obj.parentJoint > 0}


SCENE_JS = """() => {
  const gl = viewer.renderer.getContext();
  const cdl = viewer.scene_tree.children['meshcat'].children['cdl'];
  return {webgl: !!gl && !gl.isContextLost(), nodes: Object.keys(cdl.children),
          duration: viewer.animator.duration,
          clips: viewer.animator.actions.map(a => a._clip.duration)};
}"""

POSITIONS_JS = """([agent, t]) => {
  // As a user would: press play, pause, then drag the time slider to t.
  viewer.animator.play();
  viewer.animator.pause();
  viewer.animator.seek(t);
  viewer.scene.updateMatrixWorld(true);
  const root = viewer.scene_tree.children['meshcat'];
  const inv = root.object.matrixWorld.clone().invert();
  const vis = root.children['cdl'].children['agent_' + agent].children['visuals'].children;
  const out = {};
  for (const k in vis) {
    const m = vis[k].object.matrixWorld.clone().premultiply(inv).elements;
    out[k] = [m[12], m[13], m[14]];
  }
  return out;
}"""


def check_page(page, run_dir: Path, agents: list[int], start: float, end: float, tmp: Path,
               requests: list[str]) -> None:
    page.wait_for_function("typeof viewer !== 'undefined' && viewer.animator.actions.length > 0",
                           timeout=60000)
    info = page.evaluate(SCENE_JS)
    assert info["webgl"]
    for a in agents:
        assert f"agent_{a}" in info["nodes"] and f"ghost_{a}" in info["nodes"]
    assert len([n for n in info["nodes"] if n.startswith("agent_")]) == len(agents)
    assert len([n for n in info["nodes"] if n.startswith("ghost_")]) == len(agents)
    assert info["duration"] == pytest.approx(end - start, abs=1.5 / FPS)
    assert max(info["clips"]) == pytest.approx(end - start, abs=1.5 / FPS)
    for index, agent in enumerate(agents):
        got = page.evaluate(POSITIONS_JS, [agent, SEEK - start])
        want = expected_positions(run_dir, agent, SEEK, index, agents)
        # pinocchio names visual nodes "<geometry name>" in the viewer; match by name.
        assert set(want) <= {k for k in got}, (sorted(got), sorted(want))
        for name, pos in want.items():
            np.testing.assert_allclose(got[name], pos, atol=1e-4, err_msg=name)
    shot = tmp / "shot.png"
    page.wait_for_timeout(500)
    page.screenshot(path=str(shot))
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    # Background is a smooth vertical gradient; the arms are strongly coloured pixels.
    orange = (img[..., 0] > 0.7) & (img[..., 1] > 0.3) & (img[..., 1] < 0.6) & (img[..., 2] < 0.3)
    assert orange.sum() > 200, orange.sum()
    external = [u for u in requests if urlparse(u).scheme not in ("file", "data", "blob")
                and urlparse(u).hostname not in ("localhost", "127.0.0.1", None)]
    assert not external, external


def test_exported_html_in_chromium(run_dir, browser, tmp_path):
    """cdl-el play RUN --html: self-contained page, animation of the window, FK positions."""
    html = tmp_path / "play.html"
    assert main(["play", str(run_dir), "--html", str(html), "--agents", "1,3", "--start",
                 str(START), "--end", str(END), "--fps", str(FPS)]) == 0
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.goto(html.as_uri())
    check_page(page, run_dir, [1, 3], START, END, tmp_path, requests)
    assert all(u.startswith(("file:", "data:", "blob:")) for u in requests)
    page.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_server_in_chromium(run_dir, browser, tmp_path):
    """cdl-el play RUN: the live meshcat server serves the same scene and animation."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "cdl_el.app.cli", "play", str(run_dir),
                             "--port", str(port), "--start", str(START), "--end", str(END),
                             "--fps", str(FPS)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("meshcat: "):
                url = line.split()[1]
            assert proc.poll() is None, proc.stderr.read()
        assert url and urlparse(url).port == port
        page = browser.new_page(viewport={"width": 1000, "height": 700})
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(url)
        check_page(page, run_dir, [1, 2, 3, 4, 5], START, END, tmp_path, requests)
        page.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_busy_port_is_a_clear_error(run_dir):
    """A --port already in use is one line naming the port, exit code 2."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "cdl_el.app.cli", "play", str(run_dir),
                               "--port", str(port)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"port {port} is busy" in proc.stderr and "Traceback" not in proc.stderr


def test_run_directory_without_trajectory(tmp_path, capsys):
    """A directory that is not a run gives a one-line error."""
    (tmp_path / "empty").mkdir()
    assert main(["play", str(tmp_path / "empty"), "--html", str(tmp_path / "x.html")]) == 2
    assert "no trajectory.npz" in capsys.readouterr().err
