"""The timeline of a run: events that change the world (or the network) mid-run.

A config (or ``--set 'events=[...]'``) gives a top-level list of tables::

    [[events]]
    t = 100.0            # [s], applied exactly at the first step at or after t
    kind = "payload"     # what happens
    mass = 2.0           # kind-specific fields
    agent = 1            # (payload: omitted = every agent)

Each kind declares its fields (:data:`KINDS`); unknown kinds, fields or values, a ``t``
outside the run and an agent that does not exist are one-line errors naming the event.
The simulation loop stops at each event's step, applies it, and records it; the
evaluation replays the timeline so the true H of every record is that of the plant as it
was then.

Kinds:

* ``payload``: from ``t`` on, the agent carries a point mass ``mass`` [kg] at the origin of
  its tip link (the last link reached through movable joints), replacing what it carried
  before (``mass = 0`` drops it; SPEC section 7).
* ``link_down`` / ``link_up``: the graph's edge ``edge = [source, target]`` stops / resumes
  delivering messages (SPEC section 8).
* ``agent_down`` / ``agent_up``: agent ``agent`` stops / resumes sending (it keeps
  controlling its arm from its own estimate).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cdl_el.errors import ConfigError


@dataclass(frozen=True)
class EventKind:
    """The fields of one kind of event: name -> (type check, default; REQUIRED if none)."""

    name: str
    fields: dict[str, tuple[Any, Any]]
    description: str = ""


REQUIRED = object()


def _mass(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ConfigError(where, f"must be a mass >= 0 [kg], got {v!r}")
    return float(v)


def _agent(where: str, v: Any) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(where, f"must be an agent number >= 1, got {v!r}")
    return int(v)


def _required_agent(where: str, v: Any) -> int:
    agent = _agent(where, v)
    if agent is None:
        raise ConfigError(where, "is required (an agent number >= 1)")
    return agent


def _edge(where: str, v: Any) -> list[int]:
    if (not isinstance(v, list) or len(v) != 2
            or any(isinstance(x, bool) or not isinstance(x, int) or x < 0 for x in v)):
        raise ConfigError(where, f"must be [source, target] (node numbers, 0 = leader), got "
                                 f"{v!r}")
    return [int(v[0]), int(v[1])]


KINDS: dict[str, EventKind] = {
    "payload": EventKind("payload", {"mass": (_mass, REQUIRED), "agent": (_agent, None)},
                         "the agent now carries a point mass [kg] at its tip link"),
    "link_down": EventKind("link_down", {"edge": (_edge, REQUIRED)},
                           "the edge [source, target] stops delivering messages"),
    "link_up": EventKind("link_up", {"edge": (_edge, REQUIRED)},
                         "the edge [source, target] delivers messages again"),
    "agent_down": EventKind("agent_down", {"agent": (_required_agent, REQUIRED)},
                            "the agent stops sending"),
    "agent_up": EventKind("agent_up", {"agent": (_required_agent, REQUIRED)},
                          "the agent sends again"),
}
#: The kinds that change the communication graph (:mod:`cdl_el.communication`).
GRAPH_KINDS = ("link_down", "link_up", "agent_down", "agent_up")


def validate_events(raw: Any, duration: float, agents: int) -> list[dict[str, Any]]:
    """Check the ``events`` list against :data:`KINDS`, the run's duration and its agents;
    returns the events as tables with every field filled in, in time order (ties keep their
    order)."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise ConfigError("events", "must be a list of tables, e.g. events = [{t = 50.0, "
                                    "kind = \"payload\", mass = 2.0}]")
    out = []
    for k, item in enumerate(raw):
        where = f"events[{k}]"
        if not isinstance(item, Mapping):
            raise ConfigError(where, f"must be a table with t and kind, got {item!r}")
        kind = item.get("kind")
        if kind not in KINDS:
            close = difflib.get_close_matches(str(kind), list(KINDS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"{where}.kind", f"unknown event kind {kind!r}{hint} (kinds: "
                                               f"{', '.join(KINDS)})")
        t = item.get("t")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise ConfigError(f"{where}.t", f"must be a time in seconds, got {t!r}")
        if not 0.0 <= t <= duration:
            raise ConfigError(f"{where}.t", f"t = {t:g} s is outside the run [0, "
                                            f"{duration:g}] s")
        spec = KINDS[kind]
        for name in item:
            if name not in ("t", "kind") and name not in spec.fields:
                close = difflib.get_close_matches(str(name), list(spec.fields), n=1)
                hint = f"; did you mean '{close[0]}'?" if close else ""
                raise ConfigError(f"{where}.{name}", f"is not a field of a {kind!r} event"
                                                     f"{hint} (fields: t, kind, "
                                                     f"{', '.join(spec.fields)})")
        fields: dict[str, Any] = {}
        for name, (check, default) in spec.fields.items():
            if name in item:
                fields[name] = check(f"{where}.{name}", item[name])
            elif default is REQUIRED:
                raise ConfigError(f"{where}.{name}", f"is required for a {kind!r} event")
            else:
                fields[name] = default
        if fields.get("agent") is not None and fields["agent"] > agents:
            raise ConfigError(f"{where}.agent", f"agent {fields['agent']} does not exist "
                                                f"(the run has agents 1..{agents})")
        for node in fields.get("edge") or []:
            if node > agents:
                raise ConfigError(f"{where}.edge", f"names node {node}, but nodes are 0 "
                                                   f"(leader) to {agents}")
        out.append({"t": float(t), "kind": kind, **fields})
    return sorted(out, key=lambda e: e["t"])


def event_steps(events: list[dict[str, Any]], dt: float) -> list[int]:
    """The step at which each event applies: the first step at or after its t."""
    return [int(math.ceil(e["t"] / dt - 1e-9)) for e in events]


__all__ = ["GRAPH_KINDS", "KINDS", "EventKind", "event_steps", "validate_events"]
