"""Watching a run in the browser: meshcat playback, live or as one self-contained HTML file.

Every selected agent is drawn in its own slot of a row along x (the row centred on the
origin), labelled, with the leader's reference as a translucent "ghost" of the same arm at
the same base (one colour, :data:`GHOST_COLOR`, that no arm uses), animated from the
recorded trajectory with meshcat's animation controls (play, pause, time slider, speed).

Layout: a slot is as wide as the widest region an arm or its ghost sweeps over the run
(plus a small gap), each arm centred in its slot, so neighbours never overlap; the default
camera looks at the row from the front, slightly from above, from the distance that shows
all the arms sweep over the run and the labels under them (the page fits it to its window,
see :mod:`cdl_el.app.meshcat_server`). Labels are sprites: they always face the camera,
upright, dark text on a light plate. The ghost is a shell slightly larger than its arm seen
from inside, so where it sits on the arm (t = 0, exact tracking) the arm stays visible
with a rim of the ghost's colour; a legend in the page says which is which.

Scene (meshcat paths): ``/cdl/agent_<i>`` (the arm, its visuals under ``visuals/``),
``/cdl/ghost_<i>`` (the reference), ``/cdl/label_<i>``. Every arm and ghost root carries the
agent's base offset; the animation moves the visual nodes below it. An arm cut off from the
leader at a time has two copies of each visual, ``visuals/<name>/own`` (its colours) and
``visuals/<name>/cut`` (grey), which the clip's visibility keys switch at that time.

Size: a mesh is sent once (vertices float32, faces uint16 where they fit) and named by
every other arm and ghost that uses it; keyframes are float32 arrays. The HTML export needs
no server: the meshcat commands are recorded as the meshcat server would store them and
packed with the viewer's JavaScript into one page. The live server's output is drained by a
thread, so it never blocks on a full pipe.
"""

from __future__ import annotations

import atexit
import base64
import contextlib
import hashlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from cdl_el.app.meshcat_server import GHOST_OPACITY, GHOST_RGB, page_parts
from cdl_el.errors import CdlError, RunDirectoryError
from cdl_el.world.robots import example_robot_data_share, native_stderr

#: Spacing of the agents' bases along x [m] when nothing was recorded (``run --view``).
BASE_SPACING = 1.2
#: The colour of an arm cut off from the leader for good (RGBA): greyed out.
CUT_OFF_COLOR = [0.62, 0.62, 0.62, 0.55]
#: A record this close before an arm's cut-off time [s] is already drawn greyed out (records
#: and the cut-off time are both multiples of the step, up to round-off).
CUT_OFF_SLACK = 1e-9
#: The ghost's colour and opacity (RGBA).
GHOST_COLOR = [*GHOST_RGB, GHOST_OPACITY]
#: Default camera: vertical field of view, elevation above the row [deg], margin (fraction
#: of the half-width kept free at the page's edges).
CAMERA_FOV = 30.0
CAMERA_ELEVATION = 15.0
CAMERA_MARGIN = 0.02
#: How much larger than its arm the ghost is drawn, as a fraction of the slot's width.
GHOST_INFLATE = 0.015
#: Free space between neighbouring sweeps, as a fraction of the widest sweep.
SLOT_GAP = 0.03
#: The aspect the camera position set from Python assumes (the page refits it).
REFERENCE_ASPECT = 1.6
_LAYOUT_SAMPLES = 400
_OUTLINE_POINTS = 80


@dataclass
class MeshData:
    """A triangle mesh (in its geometry frame, mesh scale applied), shared by key."""

    key: str
    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) uint16 or uint32


@dataclass
class Visual:
    """One drawable geometry of an arm: a shared mesh or a meshcat primitive."""

    name: str
    index: int  # in the arm's visual model
    parent_joint: int
    color: list[float]  # RGBA
    mesh: MeshData | None
    shape: object | None
    outline: np.ndarray  # (P, 3) points bounding the geometry, in its frame


@dataclass
class PlaybackArm:
    """One agent's models for drawing: the arm and its visual geometry."""

    agent: int
    name: str
    model: pin.Model
    visual_model: pin.GeometryModel
    visuals: list[Visual] = field(default_factory=list)


@dataclass
class Recording:
    """What playback needs from a run directory, and the row's layout."""

    run_dir: Path
    t: np.ndarray
    q: np.ndarray
    q_leader: np.ndarray
    arms: list[PlaybackArm]
    spacing: float = 0.0
    #: per drawn arm: the box [lo, hi] (2, 3) its arm and ghost sweep, in its base frame
    sweeps: list[np.ndarray] = field(default_factory=list)
    #: per drawn arm: vertices of the convex hull of that region (base frame)
    hulls: list[np.ndarray] = field(default_factory=list)
    #: per drawn arm: its 4x4 base pose
    offsets: list[np.ndarray] = field(default_factory=list)
    #: per drawn arm: label centre (world) and its width and height [m]
    labels: list[tuple[np.ndarray, float, float]] = field(default_factory=list)
    #: agents the run reports cut off from the leader for good -> the time they last had a
    #: path from it [s] (None: never); drawn greyed out from then on (throughout for None)
    cut_off: dict[int, float | None] = field(default_factory=dict)


def _package_dirs(run_dir: Path, source: str) -> list[str]:
    dirs = [str(run_dir / "robots"), str(Path(source).parent)]
    with contextlib.suppress(CdlError):
        dirs.append(str(example_robot_data_share()))
    return dirs


def _visual_geometry(agent: int, model: pin.Model, urdf_text: str,
                     package_dirs: list[str]) -> pin.GeometryModel:
    """The arm's visual geometry; missing meshes warn and leave the arm without visuals."""
    try:
        # What urdfdom prints of the file at fd 2 was a warning of the run already.
        with native_stderr([]):
            return pin.buildGeomFromUrdfString(model, urdf_text, pin.GeometryType.VISUAL,
                                               package_dirs=package_dirs)
    except Exception as exc:
        warnings.warn(f"agent {agent}: meshes unavailable ({str(exc).splitlines()[0]}); "
                      "drawing it without visuals", stacklevel=2)
        return pin.GeometryModel()


# --- geometry: meshes (shared by key), primitives, outlines ---------------------------------
_MESHES: dict[tuple, tuple[MeshData, np.ndarray] | None] = {}


def _mesh_data(vertices: np.ndarray, faces: np.ndarray) -> MeshData:
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.uint16 if len(vertices) < 65536 else np.uint32)
    key = hashlib.sha1(vertices.tobytes() + faces.tobytes()).hexdigest()[:20]
    return MeshData(key, vertices, faces)


def _outline_of(points: np.ndarray, limit: int | None = _OUTLINE_POINTS) -> np.ndarray:
    """The vertices of the convex hull of ``points`` (at most ``limit`` of them)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    with contextlib.suppress(Exception):
        from scipy.spatial import ConvexHull

        points = points[ConvexHull(points).vertices]
    if limit is not None and len(points) > limit:
        points = points[np.linspace(0, len(points) - 1, limit).astype(int)]
    return points


def _mesh_from_file(obj) -> tuple[MeshData, np.ndarray] | None:
    path = getattr(obj, "meshPath", "")
    if not path or not Path(path).is_file():
        return None
    cache_key = (str(path), tuple(np.round(np.asarray(obj.meshScale, dtype=float), 12)))
    if cache_key not in _MESHES:
        _MESHES[cache_key] = None
        try:
            import trimesh

            mesh = trimesh.load(path, force="mesh")
            if len(mesh.faces):
                vertices = np.asarray(mesh.vertices, dtype=float) * np.asarray(obj.meshScale)
                data = _mesh_data(vertices, np.asarray(mesh.faces))
                _MESHES[cache_key] = (data, _outline_of(vertices))
        except Exception:
            pass
    return _MESHES[cache_key]


def _visuals(visual_model: pin.GeometryModel) -> list[Visual]:
    """What to draw for each geometry object: a shared triangle mesh where the geometry is a
    mesh file (or a BVH), otherwise meshcat's primitive (box, cylinder, ...)."""
    from pinocchio.visualize import meshcat_visualizer as pmv

    out = []
    for k, obj in enumerate(visual_model.geometryObjects):
        color = [float(c) for c in obj.meshColor]
        mesh, shape, outline = None, None, None
        if (found := _mesh_from_file(obj)) is not None:
            mesh, outline = found
        elif pmv.WITH_COAL and isinstance(obj.geometry, pmv.coal.ShapeBase):
            with warnings.catch_warnings(), contextlib.suppress(Exception):
                warnings.simplefilter("ignore")
                shape = pmv.MeshcatVisualizer.loadPrimitive(None, obj)  # uses no state
            if shape is not None:
                obj.geometry.computeLocalAABB()
                box = obj.geometry.aabb_local
                lo, hi = np.asarray(box.min_), np.asarray(box.max_)
                outline = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                    for z in (lo[2], hi[2])])
        else:
            with contextlib.suppress(Exception):
                m = pmv.loadMesh(obj.geometry)
                mesh = _mesh_data(m.vertices, m.faces)
                outline = _outline_of(m.vertices)
        if mesh is None and shape is None:
            warnings.warn(f"visual '{obj.name}' cannot be drawn; left out", stacklevel=3)
            continue
        out.append(Visual(obj.name, k, int(obj.parentJoint), color, mesh, shape, outline))
    return out


# --- loading and layout -------------------------------------------------------------------
def load_recording(run_dir: str | Path, agents: list[int] | None = None) -> Recording:
    """Read trajectory.npz and robots/ of a run; raises RunDirectoryError with one line."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirectoryError(f"run directory '{run_dir}' does not exist")
    traj = run_dir / "trajectory.npz"
    if not traj.is_file():
        raise RunDirectoryError(f"'{run_dir}' has no trajectory.npz; is it a cdl-el run "
                                "directory?")
    params_file = run_dir / "robots" / "parameters.json"
    if not params_file.is_file():
        raise RunDirectoryError(f"'{run_dir}' has no robots/parameters.json; it was written by "
                                "an older cdl-el, rerun it to play it back")
    try:
        params = json.loads(params_file.read_text())
        with np.load(traj) as f:
            t, q, q_leader = f["t"], f["q"], f["q_leader"]
    except Exception as exc:
        raise RunDirectoryError(f"'{run_dir}' is unreadable: {exc}") from None
    N = q.shape[1]
    chosen = agents or list(range(1, N + 1))
    bad = [a for a in chosen if not 1 <= a <= N]
    if bad:
        raise RunDirectoryError(f"--agents {bad} not in this run (agents 1..{N})")
    arms = []
    for i in chosen:
        entry = params[i - 1]
        urdf = run_dir / "robots" / f"agent_{i}.urdf"
        if not urdf.is_file():
            raise RunDirectoryError(f"'{run_dir}' lacks robots/agent_{i}.urdf")
        text = urdf.read_text()
        try:
            with native_stderr([]):  # urdfdom's notes of the file were the run's warnings
                model = pin.buildModelFromXML(text)
        except Exception as exc:
            raise RunDirectoryError(f"robots/agent_{i}.urdf of '{run_dir}' does not load: "
                                    f"{str(exc).splitlines()[0]}") from None
        geom = _visual_geometry(i, model, text, _package_dirs(run_dir, entry["source"]))
        arms.append(PlaybackArm(i, entry.get("robot", f"agent_{i}"), model, geom,
                                _visuals(geom)))
    rec = Recording(run_dir, t, q, q_leader, arms, cut_off=_cut_off(run_dir))
    stride = max(1, int(np.ceil(len(t) / _LAYOUT_SAMPLES)))
    picks = np.unique(np.r_[np.arange(0, len(t), stride), len(t) - 1])
    _layout(rec, [_sweep(arm, np.concatenate([q[picks, arm.agent - 1], q_leader[picks]]))
                  for arm in arms])
    return rec


def _cut_off(run_dir: Path) -> dict[int, float | None]:
    """metrics.json's agents cut off from the leader for good, with their last-path times."""
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    cut = (metrics.get("communication") or {}).get("cut_off_agents") or []
    agents = metrics.get("agents", [])
    return {int(i): agents[i - 1].get("last_path_time") if i <= len(agents) else None
            for i in cut}


def live_recording(robots, q0: np.ndarray) -> Recording:
    """A Recording without samples, for streaming a running simulation (``run --view``):
    slots from each arm's reach at q0 in every direction."""
    arms = []
    for i, robot in enumerate(robots, start=1):
        with native_stderr([]):  # urdfdom's notes of the file are the run's warnings
            model = pin.buildModelFromXML(robot.urdf_text)
        geom = _visual_geometry(i, model, robot.urdf_text, robot.package_dirs)
        arms.append(PlaybackArm(i, robot.name, model, geom, _visuals(geom)))
    # no records: q0 (and the first arm's q0 for the ghosts) only to pose the scene at first
    rec = Recording(Path("."), np.zeros(0), q0[None], q0[:1].copy(), arms)
    sweeps = []
    for arm in arms:
        box, _ = _sweep(arm, q0[arm.agent - 1][None])
        r = max(0.5 * BASE_SPACING, float(np.abs(box).max()))
        box = np.array([[-r, -r, min(box[0, 2], 0.0)], [r, r, r]])
        corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]])
        sweeps.append((box, corners))
    _layout(rec, sweeps)
    return rec


def configuration(model: pin.Model, theta: np.ndarray) -> np.ndarray:
    return pin.integrate(model, pin.neutral(model), np.asarray(theta, dtype=float))


def _points(arm: PlaybackArm, data, gdata, theta: np.ndarray) -> np.ndarray:
    """Outline points of the arm's visuals at theta, in its base frame."""
    pin.forwardKinematics(arm.model, data, configuration(arm.model, theta))
    if not arm.visuals:
        return np.array([o.translation for o in data.oMi])
    pin.updateGeometryPlacements(arm.model, data, arm.visual_model, gdata)
    return np.concatenate([v.outline @ gdata.oMg[v.index].rotation.T
                           + gdata.oMg[v.index].translation for v in arm.visuals])


def _sweep(arm: PlaybackArm, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box [lo, hi] (2, 3) the arm's visuals cover over the configurations ``thetas``,
    and the vertices of the convex hull of that region (both in the arm's base frame)."""
    data, gdata = arm.model.createData(), pin.GeometryData(arm.visual_model)
    hull, batch = np.zeros((0, 3)), []
    for i, theta in enumerate(thetas):
        batch.append(_points(arm, data, gdata, theta))
        if len(batch) == 64 or i == len(thetas) - 1:
            hull = _outline_of(np.concatenate([hull, *batch]), limit=None)
            batch = []
    if not arm.visuals:  # joint origins only: leave room for the links around them
        hull = np.concatenate([hull + d for d in 0.05 * np.vstack([np.eye(3), -np.eye(3)])])
    return np.array([hull.min(axis=0), hull.max(axis=0)]), hull


def _layout(rec: Recording, swept: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Equal slots along x, each arm's sweep centred in its slot; labels under the row."""
    n = len(rec.arms)
    sweeps = [box for box, _ in swept]
    rec.hulls = [hull for _, hull in swept]
    widths = [s[1, 0] - s[0, 0] for s in sweeps]
    rec.spacing = float(max(widths, default=1.0) * (1.0 + SLOT_GAP))
    rec.sweeps = sweeps
    rec.offsets = []
    for k, s in enumerate(sweeps):
        T = np.eye(4)
        T[0, 3] = rec.spacing * (k - (n - 1) / 2) - 0.5 * (s[0, 0] + s[1, 0])
        rec.offsets.append(T)
    if not sweeps:
        rec.labels = []
        return
    z_lo = min(s[0, 2] for s in sweeps)
    height = max(s[1, 2] for s in sweeps) - z_lo
    h = min(0.16 * rec.spacing, max(0.035 * n * rec.spacing, 0.07 * height))
    rec.labels = [(np.array([rec.spacing * (k - (n - 1) / 2), 0.0, z_lo - 0.75 * h]), 4.0 * h, h)
                  for k in range(n)]


def base_offset(rec: Recording, index: int) -> np.ndarray:
    """4x4 pose of the ``index``-th drawn agent's base (0-based order of rec.arms)."""
    return rec.offsets[index].copy()


def _three(p) -> list[float]:
    """meshcat's z-up world to three.js's y-up world (meshcat rotates its scene so)."""
    x, y, z = (float(c) for c in p)
    return [x, z, -y]


def camera_fit(rec: Recording) -> dict:
    """The default camera (three.js world coordinates, as the page fits it): the points to
    keep in view (the hull of every arm's sweep, every label's corners), the row's centre,
    the viewing direction."""
    pts = [p for hull, T in zip(rec.hulls, rec.offsets, strict=True) for p in hull + T[:3, 3]]
    for c, w, h in rec.labels:
        pts += [c + np.array([dx, 0.0, dz]) for dx in (-w / 2, w / 2) for dz in (-h / 2, h / 2)]
    pts3 = np.array([_three(p) for p in pts])
    target = 0.5 * (pts3.min(axis=0) + pts3.max(axis=0))
    e = np.radians(CAMERA_ELEVATION)
    fit = {"target": target.tolist(), "dir": [0.0, float(np.sin(e)), float(np.cos(e))],
           "right": [1.0, 0.0, 0.0], "up": [0.0, float(np.cos(e)), -float(np.sin(e))],
           "fov": CAMERA_FOV, "margin": CAMERA_MARGIN}
    # Only the points that decide the distance for some aspect are sent: the largest few
    # of a + x / tx (right edge), a - x / tx (left), a + y / ty, a - y / ty (top, bottom).
    q = pts3 - target
    a, x, y = q @ fit["dir"], q @ fit["right"], q @ fit["up"]
    ty = np.tan(np.radians(CAMERA_FOV) / 2) * (1 - CAMERA_MARGIN)
    few = min(4, len(pts3))

    def largest(score: np.ndarray) -> set[int]:
        return set(np.argpartition(-score, few - 1)[:few].tolist())

    keep = largest(a + y / ty) | largest(a - y / ty)
    for tx in np.geomspace(0.02, 5.0, 48):  # aspects from about 0.08 to 20
        keep |= largest(a + x / tx) | largest(a - x / tx)
    fit["points"] = pts3[sorted(keep)].tolist()
    return fit


def camera_position(fit: dict, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the page puts the camera for ``aspect`` and what it looks at (the same
    computation as its script): the nearest point that shows all ``fit["points"]``, shifted
    so that they are centred on the page."""
    ty = np.tan(np.radians(fit["fov"]) / 2) * (1 - fit["margin"])
    tx = ty * aspect
    c, u = np.array(fit["target"]), np.array(fit["dir"])
    r, v = np.array(fit["right"]), np.array(fit["up"])
    pts = np.array(fit["points"])

    def distance() -> float:
        q = pts - c
        a = q @ u
        return float(np.max(np.maximum(a + np.abs(q @ r) / tx, a + np.abs(q @ v) / ty)))

    for _ in range(4):
        d = distance()
        q = pts - c
        z = d - q @ u
        x, y = q @ r / z, q @ v / z
        c = c + 0.5 * (x.min() + x.max()) * d * r + 0.5 * (y.min() + y.max()) * d * v
    return c + distance() * u, c


# --- meshcat objects ----------------------------------------------------------------------
_TYPED = {np.dtype(np.float32): ("Float32Array", 0x17), np.dtype(np.float64): ("Float32Array",
          0x17), np.dtype(np.uint16): ("Uint16Array", 0x14), np.dtype(np.uint32):
          ("Uint32Array", 0x16)}


def _typed(array: np.ndarray):
    """A JavaScript typed array (a msgpack extension type, as meshcat's viewer reads them);
    float64 is sent as float32."""
    import umsgpack

    name, code = _TYPED[array.dtype]
    if name == "Float32Array":
        array = array.astype(np.float32)
    return umsgpack.Ext(code, np.ascontiguousarray(array).tobytes())


def _pack(array: np.ndarray) -> dict:
    """A buffer attribute of a three.js geometry."""
    return {"itemSize": 1 if array.ndim == 1 else array.shape[1], "type": _TYPED[array.dtype][0],
            "array": _typed(array), "normalized": False}


def _hex(rgb) -> int:
    r, g, b = (int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgb[:3])
    return (r << 16) + (g << 8) + b


def _material(color, ghost: bool):
    import meshcat.geometry as mg

    if ghost:
        # The inside of a shell slightly larger than the arm (the page inflates it): where
        # the ghost sits on its arm (t = 0, exact tracking) the arm stays visible, ringed by
        # the ghost's colour; elsewhere a translucent copy in that colour.
        return mg.MeshLambertMaterial(
            color=_hex(GHOST_RGB), opacity=GHOST_OPACITY, transparent=True, depthWrite=False,
            side=1, emissive=_hex([0.35 * c for c in GHOST_RGB]))
    return mg.MeshPhongMaterial(color=_hex(color), opacity=float(color[3]),
                                transparent=float(color[3]) < 1.0)


def _object_classes():
    import meshcat.geometry as mg

    class SharedMesh(mg.Object):
        """A mesh whose geometry is sent with its first use and named by the others."""

        def __init__(self, mesh: MeshData, material, carry: bool) -> None:
            mg.SceneElement.__init__(self)
            self.mesh, self.material, self.carry = mesh, material, carry

        def lower(self):
            guid = str(uuid.uuid1())
            geom = {"uuid": guid, "type": "_cdl_shared", "key": self.mesh.key}
            if self.carry:
                geom["geometry"] = {"type": "BufferGeometry", "data": {
                    "attributes": {"position": _pack(self.mesh.vertices)},
                    "index": _pack(self.mesh.faces.reshape(-1))}}
            data = {"metadata": {"version": 4.5, "type": "Object"}, "geometries": [geom],
                    "materials": [],
                    "object": {"uuid": self.uuid, "type": "Mesh", "geometry": guid,
                               "material": self.material.uuid,
                               "matrix": np.eye(4).ravel().tolist()}}
            self.material.lower_in_object(data)
            return data

    class Sprite(mg.Object):
        """A camera-facing picture of ``width`` x ``height`` metres, drawn over the scene."""

        def __init__(self, png: bytes, width: float, height: float) -> None:
            mg.SceneElement.__init__(self)
            self.png, self.width, self.height = png, width, height

        def lower(self):
            data = {"metadata": {"version": 4.5, "type": "Object"}, "geometries": [],
                    "materials": []}
            texture = mg.ImageTexture(mg.PngImage(self.png)).lower_in_object(data)
            material = {"uuid": str(uuid.uuid1()), "type": "SpriteMaterial", "map": texture,
                        "transparent": True, "depthTest": False, "depthWrite": False,
                        "sizeAttenuation": True}
            data["materials"].append(material)
            data["object"] = {"uuid": self.uuid, "type": "Sprite", "material": material["uuid"],
                              "matrix": np.diag([self.width, self.height, 1.0, 1.0]).ravel()
                              .tolist(), "renderOrder": 10}
            return data

    class Tagged(mg.Object):
        """Another object with three.js userData (read by the page's script)."""

        def __init__(self, inner, user_data: dict) -> None:
            mg.SceneElement.__init__(self)
            self.inner, self.user_data = inner, user_data

        def lower(self):
            data = self.inner.lower()
            data["object"]["userData"] = self.user_data
            return data

    return SharedMesh, Sprite, Tagged


def _label_png(text: str) -> bytes:
    """Dark bold text on a light, outlined plate (512 x 128 px, 4:1 like the label)."""
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    W, H = 512, 128
    img = Image.new("RGBA", (W, H), (0, 0, 0, 0))
    draw = ImageDraw.Draw(img)
    draw.rounded_rectangle([3, 3, W - 4, H - 4], radius=30, fill=(255, 255, 255, 240),
                           outline=(25, 25, 25, 255), width=6)
    path = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans",
                                                             weight="bold"))
    size = 76
    font = ImageFont.truetype(path, size)
    while size > 20 and draw.textlength(text, font=font) > W - 48:
        size -= 4
        font = ImageFont.truetype(path, size)
    draw.text((W / 2, H / 2), text, fill=(15, 15, 15, 255), font=font, anchor="mm")
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


class _SetAnimation:
    """meshcat's set_animation with each track's times and values as float32 arrays (what
    three.js's AnimationClip.parse reads), instead of one {time, value} map per key."""

    def __init__(self, clips: list[tuple[str, np.ndarray, np.ndarray]], fps: float,
                 switches: list[tuple[str, list[int], list[bool]]] = ()) -> None:
        self.clips, self.fps, self.switches = clips, fps, list(switches)

    def lower(self) -> dict:
        anims = []
        for path, frames, shown in self.switches:
            # three.js's BooleanKeyframeTrack: each value holds until the next key.
            anims.append({"path": path, "clip": {"fps": float(self.fps), "name": "default",
                                                 "tracks": [
                {"name": ".visible", "type": "boolean",
                 "times": _typed(np.asarray(frames, dtype=np.float32)),
                 "values": [bool(v) for v in shown]}]}})
        for path, pos, quat in self.clips:
            times = np.arange(len(pos), dtype=np.float32)  # in frames (three.js: / fps)
            anims.append({"path": path, "clip": {"fps": float(self.fps), "name": "default",
                                                 "tracks": [
                {"name": ".position", "type": "vector3", "times": _typed(times),
                 "values": _typed(pos)},
                {"name": ".quaternion", "type": "quaternion", "times": _typed(times),
                 "values": _typed(quat)}]}})
        return {"type": "set_animation", "path": "", "animations": anims,
                "options": {"play": False, "repetitions": 1}}


class SceneBuilder:
    """Puts the arms, ghosts and labels of a recording into a meshcat visualizer."""

    def __init__(self, vis, rec: Recording) -> None:
        SharedMesh, Sprite, Tagged = _object_classes()
        import meshcat.geometry as mg

        self.vis, self.rec = vis, rec
        self.samples = np.zeros(0, dtype=int)
        sent: set[str] = set()
        root = vis["cdl"]
        self._data = [(arm.model.createData(), pin.GeometryData(arm.visual_model))
                      for arm in rec.arms]
        #: (the time an arm was cut off [s], its visuals' two copies (own, cut)): arms
        #: drawn in their colours until then and greyed out from then on (:meth:`show`,
        #: :meth:`animate` switch the copies)
        self._cut_at: list[tuple[float, list[tuple]]] = []

        def drawn(v, color, ghost: bool):
            material = _material(color, ghost)
            if v.mesh is not None:
                obj = SharedMesh(v.mesh, material, v.mesh.key not in sent)
                sent.add(v.mesh.key)
            else:
                obj = mg.Mesh(v.shape, material)
            if ghost:
                obj = Tagged(obj, {"cdl_inflate": GHOST_INFLATE * rec.spacing})
            return obj

        for k, arm in enumerate(rec.arms):
            cut = arm.agent in rec.cut_off
            when = rec.cut_off.get(arm.agent)
            copies = []
            for prefix, ghost in (("agent", False), ("ghost", True)):
                node = root[f"{prefix}_{arm.agent}"]
                for v in arm.visuals:
                    visual = node["visuals"][v.name]
                    if cut and when is not None and not ghost:
                        # Cut off at a time: two copies posed with the visual, in its colours
                        # ("own") and grey ("cut"), one shown at a time. Groups, because the
                        # clip's visibility keys must bind to nodes that set_object does not
                        # replace: a viewer replaying the scene (the server, the HTML export)
                        # loads the clip first, and meshcat puts each object in a new child
                        # "<object>" of its group, replacing any placeholder there.
                        own, grey_copy = visual["own"], visual["cut"]
                        own.set_object(drawn(v, v.color, False))
                        grey_copy.set_object(drawn(v, CUT_OFF_COLOR, False))
                        copies.append((own, grey_copy))
                    else:
                        # One that never heard the leader is greyed out throughout.
                        grey = cut and not ghost
                        visual.set_object(drawn(v, CUT_OFF_COLOR if grey else v.color, ghost))
                node.set_transform(base_offset(rec, k))
            if copies:
                self._cut_at.append((float(when), copies))
            centre, w, h = rec.labels[k]
            label = root[f"label_{arm.agent}"]
            text = f"agent {arm.agent}"
            if cut:
                when = rec.cut_off[arm.agent]
                text += (" (never heard the leader)" if when is None
                         else f" (cut off at {when:g} s)")
            label.set_object(Sprite(_label_png(text), w, h))
            T = np.eye(4)
            T[:3, 3] = centre
            label.set_transform(T)
        if len(rec.q):
            self.show(0, moving_only=False)
        vis["/Axes"].set_property("visible", False)  # meshcat's axes would cross the middle arm
        self._camera()

    def _camera(self) -> None:
        """The default camera on the row (a fallback position for REFERENCE_ASPECT; the page
        refits it for its own aspect from ``camera.cdl_fit``)."""
        if not self.rec.arms:
            return
        fit = camera_fit(self.rec)
        cam = self.vis["/Cameras/default/rotated/<object>"]
        cam.set_property("fov", CAMERA_FOV)
        cam.set_property("position", camera_position(fit, REFERENCE_ASPECT)[0].tolist())
        cam.set_property("cdl_fit", fit)  # meshcat lower-cases property names

    def _placements(self, k: int, theta: np.ndarray):
        arm = self.rec.arms[k]
        data, gdata = self._data[k]
        pin.forwardKinematics(arm.model, data, configuration(arm.model, theta))
        pin.updateGeometryPlacements(arm.model, data, arm.visual_model, gdata)
        return gdata.oMg

    def show(self, sample: int, moving_only: bool = True) -> None:
        """Pose every arm and ghost at record ``sample``; an arm cut off from the leader by
        then is shown greyed out."""
        self.show_state(self.rec.q[sample], self.rec.q_leader[sample], moving_only)
        if not self._cut_at:
            return  # also a live view's recording, which has no times yet
        t = self.rec.t[sample]
        for when, copies in self._cut_at:
            greyed = bool(t >= when - CUT_OFF_SLACK)
            for own, grey_copy in copies:
                own.set_property("visible", not greyed)
                grey_copy.set_property("visible", greyed)

    def show_state(self, q: np.ndarray, q_ref: np.ndarray, moving_only: bool = True) -> None:
        """Pose every arm at q (N, n) and its ghost at the reference q_ref (n,)."""
        root = self.vis["cdl"]
        for k, arm in enumerate(self.rec.arms):
            for prefix, theta in (("agent", q[arm.agent - 1]), ("ghost", q_ref)):
                oMg = self._placements(k, theta)
                for v in arm.visuals:
                    if v.parent_joint or not moving_only:
                        root[f"{prefix}_{arm.agent}"]["visuals"][v.name].set_transform(
                            oMg[v.index].homogeneous)

    def animate(self, start: float, end: float, fps: float, rate: float | None = None) -> float:
        """Keyframes at ``fps`` over [start, end], played at ``rate`` frames per second
        (default ``fps``: real time); returns the clip's duration [s]."""
        t = self.rec.t
        lo = int(np.searchsorted(t, start - 1e-9))
        hi = int(np.searchsorted(t, end + 1e-9, side="right"))
        if hi - lo < 2:
            raise RunDirectoryError(f"the window [{start:g}, {end:g}] s holds fewer than two "
                                    f"records (the run spans {t[0]:g}..{t[-1]:g} s)")
        times = np.arange(t[lo], t[hi - 1] + 1e-9, 1.0 / fps)
        samples = np.unique(np.clip(np.searchsorted(t, times - 1e-9), lo, hi - 1))
        root = self.vis["cdl"]
        clips = []
        for k, arm in enumerate(self.rec.arms):
            moving = [v for v in arm.visuals if v.parent_joint > 0]
            for prefix, series in (("agent", self.rec.q[samples, arm.agent - 1]),
                                   ("ghost", self.rec.q_leader[samples])):
                pos = np.zeros((len(moving), len(samples), 3))
                quat = np.zeros((len(moving), len(samples), 4))
                for f, theta in enumerate(series):
                    oMg = self._placements(k, theta)
                    for j, v in enumerate(moving):
                        M = oMg[v.index]
                        pos[j, f] = M.translation
                        quat[j, f] = pin.Quaternion(M.rotation).coeffs()  # x, y, z, w
                # the same rotation either way: keep consecutive keys on one side
                flip = np.cumprod(np.where(np.sum(quat[:, 1:] * quat[:, :-1], axis=2) < 0,
                                           -1.0, 1.0), axis=1)
                quat[:, 1:] *= flip[..., None]
                for j, v in enumerate(moving):
                    path = root[f"{prefix}_{arm.agent}"]["visuals"][v.name].path.lower()
                    clips.append((path, pos[j], quat[j]))
        # An arm cut off within the clip turns grey at the first frame at or after that time:
        # keys at frame 0, that frame and the last (the clip's length, or three.js would end
        # the track early and restore the visibility from before).
        switches = []
        last = len(samples) - 1
        for when, copies in self._cut_at:
            cut = int(np.searchsorted(t[samples], when - CUT_OFF_SLACK))  # <= last + 1
            frames = sorted({0, min(cut, last), last})
            for pair in copies:
                for node, grey in zip(pair, (False, True), strict=True):
                    switches.append((node.path.lower(), frames,
                                     [(f >= cut) == grey for f in frames]))
        self.vis.window.send(_SetAnimation(clips, fps if rate is None else rate, switches))
        self.samples = samples
        self.anim_fps = fps
        return (len(samples) - 1) / (fps if rate is None else rate)


# --- self-contained HTML without a server ---------------------------------------------------
class RecordingWindow:
    """A stand-in for meshcat's ZMQ window that keeps the scene as the server would."""

    def __init__(self) -> None:
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()

    def send(self, command) -> None:
        import umsgpack
        from meshcat.servers.tree import find_node

        data = command.lower()
        path = [p for p in data["path"].split("/") if p]
        # Single-precision floats: keyframes dominate the file, and float32 (1e-7 relative,
        # what WebGL computes in anyway) is ample for poses.
        packed = umsgpack.packb(data, force_float_precision="single")
        node = find_node(self.tree, path)
        kind = data["type"]
        if kind == "set_object":
            node.object, node.properties = packed, []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        elif kind == "delete":
            raise NotImplementedError("delete is not recorded")

    def static_html(self, speed: float = 1.0) -> str:
        from meshcat.servers.tree import walk
        from meshcat.servers.zmqserver import VIEWER_ROOT

        blobs = []
        for node in walk(self.tree):
            blobs += ([node.object] if node.object is not None else []) + node.properties + \
                [b for b in (node.transform, node.animation) if b is not None]
        commands = ",\n".join(f'"{base64.b64encode(b).decode("ascii")}"' for b in blobs)
        js = Path(VIEWER_ROOT, "main.min.js").read_text()
        return _HTML.format(mainminjs=js, commands=commands, speed=repr(float(speed)),
                            **page_parts())


_HTML = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>cdl-el playback</title>
<style>{css}</style></head>
<body>
<div id="meshcat-pane"></div>
{legend}
<script>
{mainminjs}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{script}
</script>
<script>
(function () {{
  var commands = [
{commands}];
  for (var i = 0; i < commands.length; i++) {{
    var text = atob(commands[i]), bytes = new Uint8Array(text.length);
    for (var j = 0; j < text.length; j++) bytes[j] = text.charCodeAt(j);
    viewer.handle_command_bytearray(bytes);
  }}
  viewer.animator.mixer.timeScale = {speed};
}})();
</script>
</body>
</html>
"""


def export_html(run_dir: str | Path, out: str | Path, agents: list[int] | None = None,
                start: float | None = None, end: float | None = None, fps: float = 20.0,
                speed: float = 1.0) -> dict:
    """Write the animation of a run as one self-contained HTML file; returns a summary."""
    import meshcat

    rec = load_recording(run_dir, agents)
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    scene = SceneBuilder(vis, rec)
    t0 = rec.t[0] if start is None else start
    t1 = rec.t[-1] if end is None else end
    duration = scene.animate(t0, t1, fps)
    scene.show(int(scene.samples[0]))
    html = window.static_html(speed)
    out = Path(out)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(html)
    tmp.replace(out)
    return {"file": str(out), "frames": len(scene.samples), "duration": duration / speed,
            "agents": [a.agent for a in rec.arms], "bytes": out.stat().st_size}


# --- live server ---------------------------------------------------------------------------
class MeshcatServer:
    """A meshcat server in a subprocess whose output is drained (so it never blocks)."""

    def __init__(self, port: int | None = None) -> None:
        args = [sys.executable, "-u", "-m", "cdl_el.app.meshcat_server"]
        if port is not None:
            args += ["--port", str(port)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True, env=dict(os.environ))
        self.zmq_url = self.web_url = None
        lines = []
        while self.web_url is None:
            line = self.proc.stdout.readline().decode(errors="replace")
            if not line:
                self.proc.wait()
                detail = " ".join(x.strip() for x in lines[-2:]) or "no output"
                raise CdlError(f"the meshcat server did not start: {detail}")
            lines.append(line)
            if m := re.search(r"zmq_url=(\S+)", line):
                self.zmq_url = m.group(1)
            if m := re.search(r"web_url=(\S+)", line):
                self.web_url = m.group(1)
            if m := re.search(r"error: (.*)", line):
                self.proc.wait()
                raise CdlError(m.group(1).strip())
        self._drain = threading.Thread(target=self._drain_output, daemon=True)
        self._drain.start()
        atexit.register(self.close)  # the server runs in its own session: stop it with us

    def _drain_output(self) -> None:
        for _ in iter(self.proc.stdout.readline, b""):
            pass

    def visualizer(self):
        import meshcat

        return meshcat.Visualizer(zmq_url=self.zmq_url)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def serve(run_dir: str | Path, agents: list[int] | None = None, start: float | None = None,
          end: float | None = None, fps: float = 20.0, speed: float = 1.0,
          port: int | None = None, ready=None) -> None:
    """Start a server, print its URL, load the animation, and wait until interrupted."""
    rec = load_recording(run_dir, agents)
    server = MeshcatServer(port)
    # A terminated `cdl-el play` stops its server too (SIGTERM would skip the finally).
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        vis = server.visualizer()
        scene = SceneBuilder(vis, rec)
        t0 = rec.t[0] if start is None else start
        t1 = rec.t[-1] if end is None else end
        # The live viewer's time scale cannot be set from Python: play the frames faster.
        duration = scene.animate(t0, t1, fps, rate=fps * speed)
        scene.show(int(scene.samples[0]))
        print(f"meshcat: {server.web_url}  ({len(scene.samples)} frames, {duration:.1f} s, "
              f"agents {[a.agent for a in rec.arms]}); Ctrl-C to stop", flush=True)
        if ready is not None:
            ready(server)
        server.proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        signal.signal(signal.SIGTERM, previous)


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)

