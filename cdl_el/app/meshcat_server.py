"""``python -m cdl_el.app.meshcat_server [--port P]``: meshcat's ZMQ/websocket bridge.

The same server as ``meshcat.servers.zmqserver``, plus a fixed web port: without
``--port`` a busy default port moves to the next free one (meshcat's behaviour); a busy
``--port`` fails with one line ``error: ...`` that :class:`cdl_el.app.playback.MeshcatServer`
turns into a clear message.

The page it serves at ``/static/`` is meshcat's viewer plus cdl-el's additions, the same
as in an exported page (:func:`page_parts`): the legend (solid arm / translucent ghost),
meshes sent once and shared by every arm and ghost that uses them, and the camera fitted
to the row of arms for the window's size (until the user moves it).
"""

from __future__ import annotations

import argparse
import contextlib
import sys

#: The leader's reference ("ghost"): a colour no arm uses, and its opacity.
GHOST_RGB = (0.10, 0.90, 0.30)
GHOST_OPACITY = 0.45
GHOST_COLOR_NAME = "green"


def _css_rgba(rgb, alpha: float) -> str:
    r, g, b = (round(255 * c) for c in rgb)
    return f"rgba({r}, {g}, {b}, {alpha:g})"


PAGE_CSS = """
body {margin: 0;}
#meshcat-pane {width: 100vw; height: 100vh; overflow: hidden;}
#cdl-legend {position: absolute; left: 10px; top: 10px; z-index: 10; padding: 8px 12px;
  font: 15px/1.5 "DejaVu Sans", Arial, Helvetica, sans-serif; color: #111;
  background: rgba(255, 255, 255, 0.9); border: 1px solid #333; border-radius: 6px;
  pointer-events: none;}
#cdl-legend .sw {display: inline-block; width: 26px; height: 13px; margin-right: 8px;
  vertical-align: -1px; border: 1px solid #333; border-radius: 3px;}
"""


def legend_html() -> str:
    """The page's legend: which drawing is the agent and which the leader's reference."""
    ghost = _css_rgba(GHOST_RGB, GHOST_OPACITY)
    return (
        '<div id="cdl-legend">'
        '<div><span class="sw" style="background: #9a9a9a"></span>'
        "<b>solid</b>: agent (its own colours, labelled)</div>"
        f'<div><span class="sw" style="background: {ghost}"></span>'
        f"<b>translucent {GHOST_COLOR_NAME}</b>: leader's reference (ghost)</div>"
        "</div>")


#: Runs right after ``var viewer = new MeshCat.Viewer(...)`` in both pages.
PAGE_SCRIPT = """
(function () {
  var THREE = MeshCat.THREE;
  // Meshes are sent once: the first set_object of a mesh carries it, the others name it.
  var shared = {};
  var userMoved = false;
  var handle = viewer.handle_command.bind(viewer);
  viewer.handle_command = function (cmd) {
    if (cmd.type === "set_object" && cmd.object && cmd.object.geometries) {
      cmd.object.geometries = cmd.object.geometries.map(function (g) {
        if (g.type !== "_cdl_shared") return g;
        if (g.geometry !== undefined) shared[g.key] = g.geometry;
        var def = shared[g.key];
        if (def === undefined) {
          console.error("cdl-el: mesh " + g.key + " used before it was sent");
          return {uuid: g.uuid, type: "BufferGeometry", data: {attributes: {}}};
        }
        return Object.assign({}, def, {uuid: g.uuid});
      });
    }
    handle(cmd);
    if (cmd.type === "set_property" && cmd.property === "cdl_fit") fit();
  };
  // The camera: looking at the row's centre from the distance that shows every point of the
  // arms' sweep and their labels for this window's aspect (camera.cdl_fit, set by cdl-el),
  // with what it shows centred on the page.
  function fit() {
    var cam = viewer.camera, f = cam.cdl_fit;
    if (!f || userMoved) return;
    var w = viewer.dom_element.offsetWidth || window.innerWidth;  // as meshcat sizes it
    var h = window.innerHeight || w;
    var ty = Math.tan(f.fov * Math.PI / 360) * (1 - f.margin), tx = ty * w / h;
    var c = new THREE.Vector3().fromArray(f.target), u = new THREE.Vector3().fromArray(f.dir);
    var r = new THREE.Vector3().fromArray(f.right), v = new THREE.Vector3().fromArray(f.up);
    var d = 0, q = new THREE.Vector3();
    var distance = function () {
      d = 0;
      f.points.forEach(function (p) {
        q.fromArray(p).sub(c);
        var a = q.dot(u);
        d = Math.max(d, a + Math.abs(q.dot(r)) / tx, a + Math.abs(q.dot(v)) / ty);
      });
    };
    for (var it = 0; it < 4; it++) {  // centre the view on what it shows
      distance();
      var x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
      f.points.forEach(function (p) {
        q.fromArray(p).sub(c);
        var z = d - q.dot(u), x = q.dot(r) / z, y = q.dot(v) / z;
        x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
      });
      c.addScaledVector(r, 0.5 * (x0 + x1) * d).addScaledVector(v, 0.5 * (y0 + y1) * d);
    }
    distance();
    cam.fov = f.fov;
    cam.far = Math.max(100, 10 * d);
    cam.position.copy(c).addScaledVector(u, d);
    viewer.controls.target.copy(c);
    cam.updateProjectionMatrix();
    viewer.controls.update();
    viewer.set_dirty();
  }
  // Ghosts are shells a little larger than their arm (userData.cdl_inflate metres along the
  // normals, welded by position), drawn from the inside: where a ghost sits on its arm the
  // arm stays visible with a rim of the ghost's colour around it.
  function inflate(geometry, delta) {
    var pos = geometry.attributes.position, index = geometry.index, nv = pos.count;
    var weld = new Int32Array(nv), seen = new Map(), m = 0, i, k;
    for (i = 0; i < nv; i++) {
      var key = Math.round(pos.getX(i) * 1e5) + "," + Math.round(pos.getY(i) * 1e5) + "," +
                Math.round(pos.getZ(i) * 1e5);
      k = seen.get(key);
      if (k === undefined) { k = m++; seen.set(key, k); }
      weld[i] = k;
    }
    var acc = new Float64Array(3 * m), nf = index ? index.count : nv;
    for (var f = 0; f + 2 < nf; f += 3) {
      var a = index ? index.getX(f) : f, b = index ? index.getX(f + 1) : f + 1;
      var c = index ? index.getX(f + 2) : f + 2;
      var ux = pos.getX(b) - pos.getX(a), vx = pos.getX(c) - pos.getX(a);
      var uy = pos.getY(b) - pos.getY(a), vy = pos.getY(c) - pos.getY(a);
      var uz = pos.getZ(b) - pos.getZ(a), vz = pos.getZ(c) - pos.getZ(a);
      var n = [uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx];
      [a, b, c].forEach(function (v) {
        for (var j = 0; j < 3; j++) acc[3 * weld[v] + j] += n[j];
      });
    }
    var out = new Float32Array(3 * nv);
    for (i = 0; i < nv; i++) {
      k = 3 * weld[i];
      var l = Math.hypot(acc[k], acc[k + 1], acc[k + 2]) || 1;
      out[3 * i] = pos.getX(i) + delta * acc[k] / l;
      out[3 * i + 1] = pos.getY(i) + delta * acc[k + 1] / l;
      out[3 * i + 2] = pos.getZ(i) + delta * acc[k + 2] / l;
    }
    geometry.setAttribute("position", new THREE.BufferAttribute(out, 3));
    geometry.computeBoundingBox();
    geometry.computeBoundingSphere();
  }
  var setObject = viewer.set_object.bind(viewer);
  viewer.set_object = function (path, object) {
    if (object.userData && object.userData.cdl_inflate && object.geometry) {
      inflate(object.geometry, object.userData.cdl_inflate);
    }
    setObject(path, object);
  };
  viewer.cdl_fit = fit;
  viewer.controls.addEventListener("start", function () { userMoved = true; });
  window.addEventListener("resize", function () { requestAnimationFrame(fit); });
  requestAnimationFrame(fit);
})();
"""


def page_parts() -> dict[str, str]:
    """The pieces both pages (live and exported) add to meshcat's viewer."""
    return {"css": PAGE_CSS, "legend": legend_html(), "script": PAGE_SCRIPT}


_LIVE_HTML = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>cdl-el playback (live)</title>
<style>{css}</style></head>
<body>
<div id="meshcat-pane"></div>
{legend}
<script type="text/javascript" src="main.min.js"></script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{script}
try {{
  viewer.connect();
}} catch (e) {{
  console.info("Not connected to MeshCat websocket server: ", e);
}}
</script>
</body>
</html>
"""


def live_page() -> str:
    return _LIVE_HTML.format(**page_parts())


def _bridge_class():
    import tornado.web
    from meshcat.servers.zmqserver import (
        VIEWER_HTML,
        VIEWER_ROOT,
        StaticFileHandlerNoCache,
        WebSocketHandler,
        ZMQWebSocketBridge,
    )

    class PageHandler(tornado.web.RequestHandler):
        def get(self):
            self.set_header("Content-Type", "text/html; charset=utf-8")
            self.set_header("Cache-Control", "no-store, no-cache, must-revalidate, max-age=0")
            self.write(live_page())

    class Bridge(ZMQWebSocketBridge):
        def make_app(self):
            return tornado.web.Application([
                (r"/static/(?:" + VIEWER_HTML.replace(".", r"\.") + ")?", PageHandler),
                (r"/static/(.*)", StaticFileHandlerNoCache,
                 {"path": VIEWER_ROOT, "default_filename": VIEWER_HTML}),
                (r"/", WebSocketHandler, {"bridge": self}),
            ])

    return Bridge


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=None)
    args = p.parse_args(argv)
    bridge_class = _bridge_class()

    try:
        bridge = bridge_class(host="127.0.0.1", port=args.port)
    except OSError as exc:
        print(f"error: port {args.port} is busy ({exc.strerror}); choose another --port or "
              "omit it to take the next free one", flush=True)
        return 2
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        bridge.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
