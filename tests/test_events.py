"""The run's timeline: events apply at the first step at or after their t, are recorded in
metrics.json, and the true H of every record is that of the plant as it was then (checked
against Pinocchio on a URDF edited here by hand). A payload event at t = 0 is the static
robots.payload, and bad events are one-line errors naming the event."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from cdl_el.app.cli import main


def _run(out: Path, *extra: str) -> dict:
    assert main(["--robot", "ur5", "--agents", "2", "--duration", "2", "--out", str(out),
                 "--quiet", "--no-figures", *extra]) == 0
    with np.load(out / "trajectory.npz") as f:
        traj = {k: f[k] for k in f.files}
    return {"traj": traj, "metrics": json.loads((out / "metrics.json").read_text())}


def _with_point_mass(urdf: str, link: str, mass: float) -> str:
    """The URDF with a massive, inertia-free link fixed at the origin of ``link``."""
    extra = (f'<link name="test_payload"><inertial><origin xyz="0 0 0"/><mass value="{mass}"/>'
             '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>'
             f'<joint name="test_payload_joint" type="fixed"><parent link="{link}"/>'
             '<child link="test_payload"/><origin xyz="0 0 0"/></joint>')
    return re.sub(r"</robot>\s*$", extra + "</robot>", urdf.strip())


def _H(model: pin.Model, q, dq, dqr, ddqr) -> np.ndarray:
    data = model.createData()
    out = []
    for a, b, c, d in zip(q, dq, dqr, ddqr, strict=True):
        M = pin.crba(model, data, a)
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(model, data, a, b)
        out.append(M @ d + C @ c + pin.computeGeneralizedGravity(model, data, a))
    return np.array(out)


def test_true_H_follows_the_plant_through_a_payload_event(tmp_path):
    """A 2 kg payload picked up by agent 2 at t = 1.0005 s takes effect at the step
    t = 1.001 s: agent 2's H_true is that of the plain UR5 before and of the UR5 with the
    point mass at its tip link after; agent 1 is untouched; metrics.json records it."""
    run = _run(tmp_path / "run", "--set",
               'events=[{t = 1.0005, kind = "payload", mass = 2.0, agent = 2}]')
    events = run["metrics"]["events"]
    assert events == [{"t": 1.0005, "kind": "payload", "mass": 2.0, "agent": 2,
                       "t_applied": pytest.approx(1.001)}]
    tr = run["traj"]
    urdf = (tmp_path / "run" / "robots" / "agent_2.urdf").read_text()
    plain = pin.buildModelFromXML(urdf)
    loaded = pin.buildModelFromXML(_with_point_mass(urdf, "wrist_3_link", 2.0))
    before, after = tr["t"] < 1.001, tr["t"] >= 1.001
    for sel, model in ((before, plain), (after, loaded)):
        H = _H(model, *(tr[k][sel, 1] for k in ("q", "dq", "dqr", "ddqr")))
        np.testing.assert_allclose(tr["H_true"][sel, 1], H, rtol=1e-9, atol=1e-9)
    H1 = _H(plain, *(tr[k][after, 0] for k in ("q", "dq", "dqr", "ddqr")))
    np.testing.assert_allclose(tr["H_true"][after, 0], H1, rtol=1e-9, atol=1e-9)
    # The plant really changed: with the payload, agent 2's gravity torques are larger.
    assert np.abs(tr["H_true"][after, 1] - _H(plain, *(tr[k][after, 1] for k in (
        "q", "dq", "dqr", "ddqr")))).max() > 1.0


def test_payload_event_at_zero_is_the_static_payload(tmp_path):
    """An event giving every agent 2 kg at t = 0 runs the same arms as robots.payload = 2
    (the URDF edited with yourdfpy, whose point mass carries a 1e-6 kg m^2 regularisation)."""
    static = _run(tmp_path / "static", "--set", "robots.payload=2.0")
    event = _run(tmp_path / "event", "--set",
                 'events=[{t = 0.0, kind = "payload", mass = 2.0}]')
    np.testing.assert_allclose(event["traj"]["q"], static["traj"]["q"], atol=1e-6)
    assert np.abs(event["traj"]["q"] - _run(tmp_path / "plain")["traj"]["q"]).max() > 1e-3


@pytest.mark.parametrize("events, phrase", [
    ('[{t = 1.0, kind = "payloda", mass = 1.0}]', "'events[0].kind': unknown event kind"),
    ('[{t = 5.0, kind = "payload", mass = 1.0}]', "is outside the run [0, 2] s"),
    ('[{t = 1.0, kind = "payload", mas = 1.0}]', "did you mean 'mass'"),
    ('[{t = 1.0, kind = "payload"}]', "'events[0].mass': is required"),
    ('[{t = 1.0, kind = "payload", mass = 1.0, agent = 3}]', "agent 3 does not exist"),
    ('[{t = 1.0, kind = "payload", mass = -1.0}]', "must be a mass >= 0"),
])
def test_bad_events_are_one_line_errors(tmp_path, capsys, events, phrase):
    """Exit 2, one line naming the event's field, nothing written."""
    out = tmp_path / "run"
    code = main(["--robot", "ur5", "--agents", "2", "--duration", "2", "--out", str(out),
                 "--quiet", "--set", f"events={events}"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and phrase in err[0], err
    assert not out.exists()
