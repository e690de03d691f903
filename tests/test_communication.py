"""Layer 1 over an imperfect network (SPEC section 8): sampled messages, packet loss, both
holds, timeouts, switching topologies, failed links and agents, and the report of who lost
the leader; the channel's draws and masks, and bad input as one line naming the key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import cdl_el
from cdl_el.app.cli import main
from cdl_el.communication import Channel, settings
from cdl_el.graph import Graph, paper_tree_edges

# The paper tree 0->1, 1->2, 1->3, 3->4, 4->5 split into two graphs, neither of which has a
# spanning tree rooted at the leader; their union has.
HALF_A = [[0, 1], [1, 2], [3, 4]]
HALF_B = [[1, 3], [4, 5]]
SCHEDULE = [{"edges": HALF_A, "dwell": 0.5}, {"edges": HALF_B, "dwell": 0.5}]


def _channel(**graph) -> Channel:
    cfg = {"graph": {"period": 0.0, "loss": 0.0, "hold": "predict", "timeout": 1.0,
                     "schedule": None, **graph},
           "simulation": {"dt": 1e-3, "seed": 0}}
    g = Graph(5, paper_tree_edges())
    return Channel(g, settings(cfg, g))


def _errors(run) -> tuple[np.ndarray, np.ndarray]:
    tr = run.trajectory
    return tr["t"], np.maximum(tr["chi_error"], tr["A_error"])


# --- the channel ----------------------------------------------------------------------------
def test_losses_are_independent_and_seeded():
    """Deliveries over 4000 exchanges: each edge delivers a fraction 1 - loss (within 3
    standard deviations); the same seed draws the same losses."""
    a, b = _channel(period=0.01, loss=0.3), _channel(period=0.01, loss=0.3)
    a.update(0)
    b.update(0)
    got = np.array([a.deliveries(10 * k) for k in range(4000)])
    again = np.array([b.deliveries(10 * k) for k in range(4000)])
    assert np.array_equal(got, again)
    rate = got.mean(axis=0)
    assert np.all(np.abs(rate - 0.7) < 3 * np.sqrt(0.7 * 0.3 / 4000))
    # ... and independently: two edges lose together as often as chance says.
    both = (~got[:, 0] & ~got[:, 1]).mean()
    assert abs(both - 0.09) < 3 * np.sqrt(0.09 * 0.91 / 4000)


def test_topology_masks_and_the_freshest_leader_information():
    """A schedule cycles its sets; a down link or agent takes its edges out; with the link
    1 -> 3 down at t = 30 s the leader information of agents 3, 4, 5 freezes at 30 s, the
    others' stays current, and the outage intervals are logged."""
    ch = _channel(schedule=SCHEDULE)
    ch.update(0)
    first = ch.up.copy()
    assert ch.schedule_switches(500) and not ch.schedule_switches(499)
    ch.update(500)
    assert not (first & ch.up).any() and (first | ch.up).all()
    ch = _channel()
    ch.update(0)
    ch.now = 30000
    ch.link(1, 3, up=False)
    assert ch.up.sum() == 4
    assert ch.freshest(60.0).tolist() == [60.0, 60.0, 30.0, 30.0, 30.0]
    assert ch.outages[3] == [[30.0, None]] and ch.outages[0] == []
    ch.now = 40000
    ch.agent(1, up=False)  # agent 1 stops sending: agent 2 loses the leader too
    assert ch.freshest(60.0).tolist() == [60.0, 40.0, 30.0, 30.0, 30.0]
    ch.now = 45000
    ch.agent(1, up=True)
    ch.link(1, 3, up=True)
    assert ch.freshest(60.0).tolist() == [60.0] * 5
    assert ch.outages[1] == [[40.0, 45.0]]


def test_lossy_or_switching_but_connected_is_never_cut_off():
    """Loss does not cut an agent off (a lossy edge is up); nor does a jointly connected
    switching chain 0 -> 1 -> ... -> 7 whose leader information takes several cycles to
    reach its far end; a failed link does, for the agents below it."""
    g = Graph(7, [[k, k + 1] for k in range(7)])
    cfg = {"graph": {"period": 0.1, "loss": 0.7, "hold": "predict", "timeout": 1.0,
                     "schedule": None}, "simulation": {"dt": 1e-3, "seed": 0}}
    ch = Channel(g, settings(cfg, g))
    ch.update(0)
    for k in range(600):
        ch.deliveries(100 * k)
    assert ch.cut_off(60.0) == []
    even = [[k, k + 1] for k in range(0, 7, 2)]
    odd = [[k, k + 1] for k in range(1, 7, 2)]
    cfg["graph"] = {**cfg["graph"], "period": 0.0, "loss": 0.0,
                    "schedule": [{"edges": even, "dwell": 0.5}, {"edges": odd, "dwell": 0.5}]}
    ch = Channel(g, settings(cfg, g))
    for step in range(0, 60001, 500):
        ch.update(step)
    assert ch.cut_off(60.0) == []
    ch.now = 60000
    ch.link(3, 4, up=False)
    for step in range(60500, 62501, 500):
        ch.update(step)
    assert ch.cut_off(62.5) == [4, 5, 6, 7]


# --- bad input ------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "key"), [
    (["--set", "graph.edges=[[0, 1], [1, 9]]"], "graph.edges"),
    (["--set", "graph.period=0.01", "--set", "graph.loss=1.0"], "graph.loss"),
    (["--set", "graph.period=0.01", "--set", "graph.loss=-0.1"], "graph.loss"),
    (["--set", "graph.loss=0.2"], "graph.loss"),  # loss needs sampled messages
    (["--set", "graph.period=-0.01"], "graph.period"),
    (["--set", "graph.period=0.0105"], "graph.period"),  # not a multiple of dt
    (["--set", "graph.hold=first_order"], "graph.hold"),
    (["--set", "graph.timeout=0"], "graph.timeout"),
    (["--set", "graph.schedule=[{edges = [[0, 1], [1, 2]], dwell = 0.5}]"], "graph.schedule"),
    (["--set", "graph.schedule=[{edges = [[0, 1]], dwell = 0}]"], "graph.schedule[0].dwell"),
    (["--set", 'events=[{t = 1.0, kind = "link_down", edge = [2, 3]}]'], "events[0].edge"),
    (["--set", 'events=[{t = 1.0, kind = "link_down", edge = [1, 7]}]'], "events[0].edge"),
    (["--set", 'events=[{t = 1.0, kind = "agent_down", agent = 6}]'], "events[0].agent"),
    (["--set", 'events=[{t = 1.0, kind = "agent_down"}]'], "events[0].agent"),
])
def test_bad_communication_input_is_one_line_exit_2(args, key, tmp_path, capsys):
    """Exit 2, one line naming the key (the schedule's: the unreachable agents), no run."""
    out = tmp_path / "run"
    code = main(["--duration", "2", "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and key in err, err
    assert not out.exists()
    if key == "graph.schedule":
        assert "[3, 4, 5]" in err


def test_period_zero_is_the_paper_estimator_exactly():
    """graph.period = 0 is the paper's run bit for bit; so is the message path of the
    kernels (forced by a link_up event on an edge that is up) with every edge up."""
    base = cdl_el.run(duration=3, figures=False)
    zero = cdl_el.run(duration=3, set={"graph.period": 0.0}, figures=False)
    forced = cdl_el.run(duration=3, figures=False, set={
        "events": [{"t": 0.0, "kind": "link_up", "edge": [1, 3]}]})
    for key in ("q", "chi_error", "A_error", "tau"):
        assert np.array_equal(base.trajectory[key], zero.trajectory[key])
        assert np.array_equal(base.trajectory[key], forced.trajectory[key])


# --- scenarios of the issue -----------------------------------------------------------------
@pytest.mark.slow
def test_sampled_lossy_messages_with_prediction(tmp_path):
    """Paper scenario, graph.period = 0.01 s, loss 0.3, default hold: every estimator
    error below 1e-3 by t = 60 s, tracking after 100 s within 0.025 rad, learned models
    within 3 %; the zero-order hold leaves a floor of order h |chi0'| that the summary
    reports (its estimator does not converge)."""
    run = cdl_el.run(set={"graph.period": 0.01, "graph.loss": 0.3}, figures=False)
    t, err = _errors(run)
    assert err[t >= 60].max() < 1e-3
    tr = run.trajectory
    track = np.linalg.norm(tr["q"] - tr["q_leader"][:, None], axis=2)
    assert track[t >= 100].max() <= 0.025
    assert run.metrics["summary"]["learned_H_relative_rms_max"] <= 0.03
    assert run.metrics["communication"]["loss"] == 0.3
    zoh = cdl_el.run(duration=100, figures=False, set={
        "graph.period": 0.01, "graph.loss": 0.3, "graph.hold": "zero_order"})
    t, err = _errors(zoh)
    floor = err[t >= 60].max()
    speed = np.abs(tr["dq_leader"]).max()
    assert 1e-3 < floor < 20 * 0.01 * speed  # a floor, of order h |chi0'|
    assert not any(a["estimator_converged"] for a in zoh.metrics["agents"])


@pytest.mark.slow
def test_switching_topology_jointly_connected_converges():
    """Two graphs, neither with a spanning tree, switching every 0.5 s: errors below 1e-3 by
    t = 80 s; nobody is reported cut off."""
    run = cdl_el.run(duration=100, figures=False, set={"graph.schedule": SCHEDULE})
    t, err = _errors(run)
    assert err[t >= 80].max() < 1e-3
    assert run.metrics["communication"]["cut_off_agents"] == []
    assert all(a["estimator_converged"] for a in run.metrics["agents"])


@pytest.mark.slow
def test_failed_link_cuts_off_a_subtree(tmp_path, capsys):
    """link_down of 1 -> 3, the only edge into the subtree {3, 4, 5}, at t = 30 s: those
    agents are named in one warning line and in metrics.json, their last-path time is 30 s,
    and agents 1 and 2 track as in the fault-free run (within 1.2x)."""
    out = tmp_path / "cut"
    code = main(["--duration", "150", "--out", str(out), "--no-figures", "--set",
                 'events=[{t = 30.0, kind = "link_down", edge = [1, 3]}]'])
    captured = capsys.readouterr()
    assert code in (0, 4)
    warnings = [line for line in captured.err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "agents 3, 4, 5 cut off" in warnings[0], captured.err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["communication"]["cut_off_agents"] == [3, 4, 5]
    assert [a["last_path_time"] for a in metrics["agents"]] == [150.0, 150.0, 30.0, 30.0, 30.0]
    assert metrics["agents"][2]["leader_outages"] == [[30.0, None]]
    assert "last path from the leader" in captured.out
    fault_free = cdl_el.run(duration=150, figures=False)
    for i in (0, 1):
        key = "tracking_error_rms_last_two_periods"
        assert metrics["agents"][i][key] <= 1.2 * fault_free.metrics["agents"][i][key]


@pytest.mark.slow
def test_agent_down_and_up():
    """agent_down of agent 1 (the only one the leader talks to) at 50 s, agent_up at 80 s:
    the others lose the leader in between and re-converge (errors below 1e-3 by 120 s).
    Brought down before the estimators have converged (5 s to 30 s), the outage shows: the
    others' errors stay above 1e-3 until it ends, and are below it by 80 s."""
    run = cdl_el.run(duration=150, figures=False, set={"events": [
        {"t": 50.0, "kind": "agent_down", "agent": 1},
        {"t": 80.0, "kind": "agent_up", "agent": 1}]})
    t, err = _errors(run)
    assert err[t >= 120, 1:].max() < 1e-3
    assert run.metrics["agents"][1]["leader_outages"] == [[50.0, 80.0]]
    assert run.metrics["communication"]["cut_off_agents"] == []
    early = cdl_el.run(duration=100, figures=False, set={"events": [
        {"t": 5.0, "kind": "agent_down", "agent": 1},
        {"t": 30.0, "kind": "agent_up", "agent": 1}]})
    t, err = _errors(early)
    assert err[(t >= 25) & (t < 30), 1:].max() > 1e-3
    assert err[t >= 80, 1:].max() < 1e-3


@pytest.mark.slow
def test_estimator_figure_marks_graph_events(tmp_path):
    """The estimator-error figure is drawn with the graph's events in its legend."""
    run = cdl_el.run(duration=40, set={"events": [
        {"t": 20.0, "kind": "link_down", "edge": [1, 3]}]})
    fig = run.figures()["estimator_errors"]
    texts = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert any("link_down 1->3 at 20 s" in t for t in texts), texts
    assert Path(run.path, "figures", "estimator_errors.png").is_file()


def test_playback_greys_out_an_agent_from_when_it_was_cut_off(tmp_path):
    """An agent the run reports cut off at t = 1 s keeps its URDF colours until then and is
    greyed out from then on: posed at a record, its grey copy is shown from the first record
    at or after 1 s; in the clip, a visibility key switches the two copies at the first frame
    at or after 1 s and holds to the last frame; its label says when. The others keep their
    colours throughout, with no switch."""
    from cdl_el.app.playback import CUT_OFF_COLOR, SceneBuilder, load_recording

    out = tmp_path / "run"
    assert main(["--duration", "3", "--out", str(out), "--quiet", "--no-figures", "--set",
                 'events=[{t = 1.0, kind = "link_down", edge = [1, 3]}]', "--set",
                 "graph.timeout=0.5"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["communication"]["cut_off_agents"] == [3, 4, 5]
    rec = load_recording(out)
    assert rec.cut_off == {3: 1.0, 4: 1.0, 5: 1.0}
    colours: dict[str, list] = {}
    visible: dict[str, bool] = {}
    sent: list[dict] = []

    class Window:
        def send(self, command) -> None:
            sent.append(command.lower())

    class Node:
        window = Window()

        def __init__(self, path: str) -> None:
            self.path = path

        def __getitem__(self, key: str) -> Node:
            return Node(f"{self.path}/{key}")

        def set_object(self, obj) -> None:
            material = getattr(obj, "material", None) or getattr(
                getattr(obj, "inner", None), "material", None)
            if material is not None:
                colours[self.path] = [material.color, material.opacity]

        def set_transform(self, *_): pass

        def set_property(self, key, value) -> None:
            if key == "visible":
                visible[self.path] = value

    scene = SceneBuilder(Node(""), rec)
    grey = sum(int(round(255 * c)) << s for c, s in zip(CUT_OFF_COLOR[:3], (16, 8, 0),
                                                          strict=True))
    names = [v.name for v in rec.arms[2].visuals]
    arm3 = {name: colours[f"/cdl/agent_3/visuals/{name}/own"] for name in names}
    arm1 = {name: colours[f"/cdl/agent_1/visuals/{name}"] for name in names}
    assert arm3 == arm1 and all(c[0] != grey for c in arm1.values())
    assert all(colours[f"/cdl/agent_3/visuals/{name}/cut"][0] == grey for name in names)
    assert not any("/agent_1/" in p and p.endswith("/cut") for p in colours)

    def greyed(agent: int) -> set[bool]:
        base = f"/cdl/agent_{agent}/visuals/"
        return {not visible[f"{base}{name}/own"] and visible[f"{base}{name}/cut"]
                for name in names}

    first = int(np.searchsorted(rec.t, 1.0 - 1e-9))
    assert greyed(3) == {False}  # the builder shows record 0
    scene.show(first)
    assert greyed(3) == greyed(4) == {True}
    scene.show(first - 1)
    assert greyed(3) == {False}

    scene.animate(0.0, 3.0, 25.0)
    [command] = sent
    t = rec.t[scene.samples]
    frame = int(np.argmax(t >= 1.0 - 1e-9))
    last = len(t) - 1
    assert 0 < frame < last and t[frame - 1] < 1.0
    switches = {a["path"]: a["clip"]["tracks"][0] for a in command["animations"]
                if a["clip"]["tracks"][0]["name"] == ".visible"}
    assert len(switches) == 2 * 3 * len(names)  # two copies of each visual of agents 3-5
    for name in names:
        base = f"/cdl/agent_3/visuals/{name}"
        colour, cut = switches[f"{base}/own"], switches[f"{base}/cut"]
        assert colour["type"] == cut["type"] == "boolean"
        for track in (colour, cut):
            times = track["times"]
            times = np.frombuffer(times.data, np.float32) if hasattr(times, "data") else times
            assert list(times) == [0, frame, last]
        assert colour["values"] == [True, False, False] and cut["values"] == [False, True, True]
    assert not any("/agent_1/" in p for p in switches)
