"""Playback in a real headless Chromium: the exported HTML and the live meshcat server.

Checks WebGL, one scene node per arm and per ghost, the animation length, link world
positions after seeking against Pinocchio's forward kinematics of the recorded q (1e-4 m),
a screenshot that shows the arms, and that nothing outside localhost / file:// is requested.
What a person sees, at the clip's start, with the page's own camera: every label is upright
and readable (ray casts through its top and bottom hit the top and bottom of its picture;
tall enough; dark text on a light plate, in the texture and in the screenshot), the legend
names the solid arm and the ghost's colour, the ghost has a colour no arm has, the row of
arms fills the page's width with each arm in view, and (five UR5s over 20 s) each arm
takes its fifth of the width, the ghost shows where it sits on its arm (t = 0), and the page
is at most 10 MB. Skipped only where no Chromium is installed (``.ci/run`` installs Debian's).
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
# One worker launches the browser and computes the module's runs (pytest -n: module
# fixtures are per worker; split over two workers, both would compute them).
pytestmark = [pytest.mark.skipif(CHROMIUM is None, reason="no Chromium found (apt-get install "
                                                          "chromium)"),
              pytest.mark.xdist_group("playback")]
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader"]
START, END, FPS, SEEK = 2.0, 8.0, 25.0, 4.4
VIEWPORT = {"width": 1000, "height": 700}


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


LAYOUT_JS = """(agents) => {
  // Every vertex of every arm and ghost at the clip's start, through the page's camera:
  // their extents as fractions of the canvas (x from the left, y from the top).
  const THREE = MeshCat.THREE, cam = viewer.camera;
  viewer.animator.play();
  viewer.animator.pause();
  viewer.animator.seek(0);
  viewer.scene.updateMatrixWorld(true);
  cam.updateMatrixWorld();
  const cdl = viewer.scene_tree.children['meshcat'].children['cdl'];
  const v = new THREE.Vector3(), out = {};
  for (const a of agents) for (const kind of ['agent', 'ghost']) {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    cdl.children[kind + '_' + a].object.traverse(o => {
      if (!o.isMesh) return;
      const p = o.geometry.attributes.position;
      for (let i = 0; i < p.count; i++) {
        v.fromBufferAttribute(p, i).applyMatrix4(o.matrixWorld).project(cam);
        x0 = Math.min(x0, v.x); x1 = Math.max(x1, v.x);
        y0 = Math.min(y0, v.y); y1 = Math.max(y1, v.y);
      }
    });
    out[kind + '_' + a] = [(x0 + 1) / 2, (x1 + 1) / 2, (1 - y1) / 2, (1 - y0) / 2];
  }
  return out;
}"""

LABELS_JS = """(agents) => {
  // Each label as drawn: ray casts from the camera through screen points find which point of
  // the label's picture (texture u, v; v = 1 is the picture's top row) is seen there.
  const THREE = MeshCat.THREE, cam = viewer.camera;
  viewer.scene.updateMatrixWorld(true);
  cam.updateMatrixWorld();
  const cdl = viewer.scene_tree.children['meshcat'].children['cdl'];
  const el = viewer.renderer.domElement, W = el.clientWidth, H = el.clientHeight;
  const rc = new THREE.Raycaster(), out = {};
  const lin = c => (c /= 255) <= 0.03928 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4);
  const lum = (r, g, b) => 0.2126 * lin(r) + 0.7152 * lin(g) + 0.0722 * lin(b);
  for (const a of agents) {
    const s = cdl.children['label_' + a].children['<object>'].object;
    const c = new THREE.Vector3().setFromMatrixPosition(s.matrixWorld).project(cam);
    const uvAt = (x, y) => {
      rc.setFromCamera(new THREE.Vector2(x, y), cam);
      const hit = rc.intersectObject(s);
      return hit.length ? [hit[0].uv.x, hit[0].uv.y] : null;
    };
    const edge = (dx, dy) => {  // walk from the centre in steps of one pixel until off the label
      let k = 0;
      while (k < 2000 && uvAt(c.x + (k + 1) * dx, c.y + (k + 1) * dy)) k++;
      return k;
    };
    const sx = 2 / W, sy = 2 / H;
    const up = edge(0, sy), down = edge(0, -sy), left = edge(-sx, 0), right = edge(sx, 0);
    // contrast of the picture: its text (darkest 3 % of opaque pixels) against its plate (median)
    const img = s.material.map.image, cv = document.createElement('canvas');
    cv.width = img.width; cv.height = img.height;
    const ctx = cv.getContext('2d');
    ctx.drawImage(img, 0, 0);
    const d = ctx.getImageData(0, 0, cv.width, cv.height).data, L = [];
    for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 200) L.push(lum(d[i], d[i + 1], d[i + 2]));
    L.sort((p, q) => p - q);
    const dark = L[Math.floor(0.03 * L.length)], light = L[Math.floor(0.5 * L.length)];
    out[a] = {type: s.type, flipY: s.material.map.flipY, rotation: s.material.rotation,
              centre: [(c.x + 1) / 2 * W, (1 - c.y) / 2 * H],
              height: up + down, width: left + right,
              top: uvAt(c.x, c.y + 0.6 * up * sy), bottom: uvAt(c.x, c.y - 0.6 * down * sy),
              left: uvAt(c.x - 0.6 * left * sx, c.y), right: uvAt(c.x + 0.6 * right * sx, c.y),
              contrast: (light + 0.05) / (dark + 0.05)};
  }
  return out;
}"""

LEGEND_JS = """() => {
  const e = document.getElementById('cdl-legend');
  if (!e) return null;
  const r = e.getBoundingClientRect();
  const cdl = viewer.scene_tree.children['meshcat'].children['cdl'];
  const colours = kind => {
    const out = new Set();
    for (const name in cdl.children) {
      if (!name.startsWith(kind)) continue;
      cdl.children[name].object.traverse(o => {
        if (o.isMesh) out.add(o.material.color.getHexString() + '/'
                              + o.material.opacity.toFixed(2));
      });
    }
    return [...out];
  };
  return {text: e.innerText, rect: [r.left, r.top, r.right, r.bottom],
          display: getComputedStyle(e).display, visibility: getComputedStyle(e).visibility,
          swatches: [...e.querySelectorAll('.sw')].map(x => getComputedStyle(x).backgroundColor),
          agent: colours('agent_'), ghost: colours('ghost_')};
}"""


FIT_JS = """() => {
  // The points the camera was fitted to (the arms' sweep over the run, the labels), through
  // the page's camera: how far they reach towards the left/right and bottom/top edges.
  const THREE = MeshCat.THREE, cam = viewer.camera;
  cam.updateMatrixWorld();
  const v = new THREE.Vector3(), pts = cam.cdl_fit.points;
  let l = 0, r = 0, b = 0, t = 0;
  for (const p of pts) {
    v.fromArray(p).project(cam);
    l = Math.max(l, -v.x); r = Math.max(r, v.x); b = Math.max(b, -v.y); t = Math.max(t, v.y);
  }
  return {n: pts.length, x: [l, r], y: [b, t]};
}"""


def ghost_coloured(img: np.ndarray) -> np.ndarray:
    """Pixels of the ghost's green (over an arm or the blue background)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (g > 0.5) & (g > r + 0.2) & (g > b + 0.1)


def luminance(img: np.ndarray) -> np.ndarray:
    return img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])


def check_view(page, agents: list[int], tmp: Path) -> dict:
    """Labels, legend, ghost colour and framing at the clip's start, as the page shows them;
    returns the measured layout and labels."""
    from cdl_el.app.playback import GHOST_COLOR

    layout = page.evaluate(LAYOUT_JS, agents)
    page.wait_for_timeout(300)
    shot = tmp / "start.png"
    page.screenshot(path=str(shot))
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    H, W = img.shape[:2]
    labels = page.evaluate(LABELS_JS, agents)
    for a in agents:
        lab = labels[str(a)]
        assert lab["type"] == "Sprite" and lab["rotation"] == 0 and lab["flipY"], lab
        # upright: the picture's top is seen above its bottom, its left left of its right
        assert lab["top"] and lab["bottom"] and lab["top"][1] > lab["bottom"][1] + 0.3, lab
        assert lab["left"] and lab["right"] and lab["left"][0] < lab["right"][0] - 0.3, lab
        assert lab["height"] >= 20 and lab["width"] >= 3 * lab["height"] - 4, lab  # pixels
        assert lab["contrast"] >= 7, lab  # WCAG AAA for text
        x, y = lab["centre"]
        box = img[int(y - 0.3 * lab["height"]):int(y + 0.3 * lab["height"]),
                  int(x - 0.4 * lab["width"]):int(x + 0.4 * lab["width"])]
        L = luminance(box)
        assert np.quantile(L, 0.5) > 0.8 and np.quantile(L, 0.02) < 0.2, (a, lab)
        # the label belongs to its arm: it is under it and nearest to it
        x0, x1, _, y1 = layout[f"agent_{a}"]
        centres = {b: 0.5 * (layout[f"agent_{b}"][0] + layout[f"agent_{b}"][1]) for b in agents}
        assert min(centres, key=lambda b: abs(centres[b] - x / W)) == a, (a, x / W, centres)
        assert y / H > y1 - 0.02, (a, y / H, y1)
    legend = page.evaluate(LEGEND_JS)
    assert legend and legend["display"] != "none" and legend["visibility"] == "visible"
    assert "agent" in legend["text"] and "leader" in legend["text"] and "green" in legend["text"]
    left, top, right, bottom = legend["rect"]
    assert 0 <= left < right <= W and 0 <= top < bottom <= 0.2 * H, legend
    rgb = [round(255 * c) for c in GHOST_COLOR[:3]]
    assert legend["swatches"][1] == f"rgba({rgb[0]}, {rgb[1]}, {rgb[2]}, {GHOST_COLOR[3]:g})"
    ghost = f"{rgb[0]:02x}{rgb[1]:02x}{rgb[2]:02x}/{GHOST_COLOR[3]:.2f}"
    assert legend["ghost"] == [ghost], legend
    assert all(c.split("/")[0] != ghost.split("/")[0] for c in legend["agent"]), legend
    # framing: the camera shows all the arms sweep over the run and their labels, tightly
    # (to the page's edges, left and right or top and bottom); every arm and ghost in view,
    # left to right in agent order, the row over most of the width
    fit = page.evaluate(FIT_JS)
    assert fit["n"] > 0 and max(fit["x"] + fit["y"]) <= 1.0 + 1e-6, fit
    assert min(fit["x"]) >= 0.95 or min(fit["y"]) >= 0.95, fit
    assert abs(fit["x"][0] - fit["x"][1]) < 0.02 and abs(fit["y"][0] - fit["y"][1]) < 0.02, fit
    for name, (x0, x1, y0, y1) in layout.items():
        assert 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1, (name, layout[name])
    lefts = [layout[f"agent_{a}"][0] for a in agents]
    assert lefts == sorted(lefts)
    span = [min(v[0] for v in layout.values()), max(v[1] for v in layout.values())]
    assert span[1] - span[0] >= 0.6, span
    return {"layout": layout, "labels": labels, "img": img, "span": span}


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
    # the ghost: where it is apart from its arm, its colour shows
    assert ghost_coloured(img).sum() > 200, ghost_coloured(img).sum()
    check_view(page, agents, tmp)
    external = [u for u in requests if urlparse(u).scheme not in ("file", "data", "blob")
                and urlparse(u).hostname not in ("localhost", "127.0.0.1", None)]
    assert not external, external


@pytest.mark.slow  # a real browser or server: the full suite
def test_exported_html_in_chromium(run_dir, browser, tmp_path):
    """cdl-el play RUN --html: self-contained page, animation of the window, FK positions."""
    html = tmp_path / "play.html"
    assert main(["play", str(run_dir), "--html", str(html), "--agents", "1,3", "--start",
                 str(START), "--end", str(END), "--fps", str(FPS)]) == 0
    page = browser.new_page(viewport=VIEWPORT)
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


@pytest.mark.slow  # a real browser or server: the full suite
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
        page = browser.new_page(viewport=VIEWPORT)
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(url)
        check_page(page, run_dir, [1, 2, 3, 4, 5], START, END, tmp_path, requests)
        page.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.slow  # a real browser or server: the full suite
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


CUT_COPIES_JS = """(t) => {
  // Through the page's own animation mixer: agent 3's two copies of each visual at time t.
  viewer.animator.play();
  viewer.animator.pause();
  viewer.animator.seek(t);
  const visuals = viewer.scene_tree.children['meshcat'].children['cdl']
      .children['agent_3'].children['visuals'].children;
  return Object.values(visuals).map(v => [v.children['own'].object.visible,
                                          v.children['cut'].object.visible]);
}"""


@pytest.mark.slow  # a real browser or server: the full suite
def test_an_arm_turns_grey_when_it_is_cut_off_in_chromium(browser, tmp_path):
    """Link 1->3 fails at 1 s and agents 3-5 are cut off for good: in the exported page,
    the clip sought to 0.5 s shows agent 3 in its own colours (the grey copy hidden), and
    sought to 2 s and to its end the grey copy instead: three.js's mixer plays the
    visibility keys."""
    from cdl_el.app.playback import export_html

    out = tmp_path / "run"
    assert main(["--duration", "3", "--out", str(out), "--quiet", "--no-figures", "--set",
                 'events=[{t = 1.0, kind = "link_down", edge = [1, 3]}]', "--set",
                 "graph.timeout=0.5"]) == 0
    html = tmp_path / "cut.html"
    export_html(out, html)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(html.as_uri())
    page.wait_for_function("typeof viewer !== 'undefined' && viewer.animator.actions.length > 0",
                           timeout=120000)
    before = page.evaluate(CUT_COPIES_JS, 0.5)
    assert before and all(c == [True, False] for c in before), before
    for t in (2.0, 3.0):
        after = page.evaluate(CUT_COPIES_JS, t)
        assert len(after) == len(before) and all(c == [False, True] for c in after), (t, after)
    page.close()


# --- five UR5 arms over 20 s ---------------------------------------------------------------
@pytest.fixture(scope="module")
def ur5_page(tmp_path_factory) -> tuple[Path, Path, dict]:
    """A 20 s run of five UR5s and its page at the default fps (what a user exports)."""
    from cdl_el.app.playback import export_html

    out = tmp_path_factory.mktemp("ur5") / "run"
    assert main(["--robot", "ur5", "--agents", "5", "--duration", "20", "--no-figures",
                 "--quiet", "--out", str(out)]) == 0
    html = out.parent / "ur5.html"
    info = export_html(out, html)
    return out, html, info


@pytest.mark.slow  # a real browser or server: the full suite
def test_five_ur5_page_is_at_most_10_mb(ur5_page):
    """Meshes are sent once for all ten arms and ghosts; keyframes are float32 arrays."""
    _, html, info = ur5_page
    assert info["agents"] == [1, 2, 3, 4, 5] and info["duration"] == pytest.approx(20.0)
    assert info["frames"] == 401  # 20 s at the default 20 fps
    size = html.stat().st_size
    print(f"five UR5s, 20 s at 20 fps: {size / 1e6:.2f} MB")
    assert size <= 10e6, size


@pytest.mark.slow  # a real browser or server: the full suite
def test_five_ur5_view_in_chromium(ur5_page, browser, tmp_path):
    """Each of five UR5 arms takes its fifth of the page width at the start, the labels are
    upright and readable, and the ghost (on its arm at t = 0) shows as a rim of its colour."""
    run_dir, html, _ = ur5_page
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(html.as_uri())
    page.wait_for_function("typeof viewer !== 'undefined' && viewer.animator.actions.length > 0",
                           timeout=120000)
    agents = [1, 2, 3, 4, 5]
    with np.load(run_dir / "trajectory.npz") as f:
        assert np.allclose(f["q"][0], f["q_leader"][0])  # the ghost sits on its arm at t = 0
    view = check_view(page, agents, tmp_path)
    layout, labels, img = view["layout"], view["labels"], view["img"]
    H, W = img.shape[:2]
    widths = [layout[f"agent_{a}"][1] - layout[f"agent_{a}"][0] for a in agents]
    # each arm's share of the width (between the midpoints to its neighbours' slots) ...
    centres = [labels[str(a)]["centre"][0] / W for a in agents]
    shares = np.diff(centres)
    print("arm widths (fraction of the page width):", np.round(widths, 3),
          "slots:", np.round(shares, 3))
    assert np.all(shares >= 0.95 / 5), shares
    # ... and the arm itself: five disjoint arms with room between them cannot each take a
    # full fifth; each UR5 in its start pose spans at least 0.8 of a fifth
    assert min(widths) >= 0.8 / 5, widths
    grey = (img.min(axis=2) > 0.55) & (np.ptp(img, axis=2) < 0.12)
    green = ghost_coloured(img)
    for a in agents:
        x0, x1, y0, y1 = layout[f"agent_{a}"]
        box = (slice(int(y0 * H), int(y1 * H)), slice(int(x0 * W), int(x1 * W)))
        assert grey[box].sum() > 1500, (a, grey[box].sum())  # the arm, not hidden by its ghost
        assert green[box].sum() > 150, (a, green[box].sum())  # the ghost's rim around it
    page.close()
