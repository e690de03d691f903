"""Scenario configuration: TOML in, a validated and fully resolved dict out.

Every key is declared in :data:`SCHEMA` with its type and default. Unknown keys (with
the closest valid one suggested), wrong types, wrong shapes and out-of-range values
raise :class:`~cdl_el.errors.ConfigError` naming the dotted key. Shapes that depend on
the robots (A0 is 2n x 2n, one initial condition per agent) are checked in
:mod:`cdl_el.scenario`, once the robots are loaded.

Relative URDF paths are resolved against the directory of the config file, so the
resolved config written into a run directory is self-contained.
"""

from __future__ import annotations

import copy
import difflib
import math
import re
import sys
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from cdl_el.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: Name of the bundled paper scenario.
DEFAULT_SCENARIO = "paper_2dof"
#: The value of a key the design step (:mod:`cdl_el.design`) resolves from the arm's nominal
#: description; the default of every designable key.
AUTO = "auto"
#: Joint names matching this belong to a hand or gripper, not to the arm: such a joint and
#: everything it moves are locked by default (``robots.lock_pattern``).
DEFAULT_LOCK_PATTERN = r"(finger|gripper|hand|knuckle|thumb|palm|jaw)"

#: The worlds of SPEC section 7 (``environment.preset``, ``--environment``).
ENVIRONMENT_PRESETS = ("air", "space", "underwater")
#: Keys of the ``environment`` table that only the fluid uses.
FLUID_KEYS = ("fluid_density", "surface", "link_density", "drag_coefficient")

# --- value checkers -----------------------------------------------------------------------
Checker = Callable[[str, Any], Any]


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(v: Any, key: str) -> float:
    if not _is_number(v):
        raise ConfigError(key, f"must be a number, got {type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise ConfigError(key, f"must be finite, got {v!r}")
    return float(v)


def real(lo: float | None = None, hi: float | None = None, *, strict_lo: bool = False) -> Checker:
    """A finite float, optionally bounded."""

    def check(key: str, v: Any) -> float:
        x = _number(v, key)
        if lo is not None and (x < lo or (strict_lo and x == lo)):
            raise ConfigError(key, f"must be {'>' if strict_lo else '>='} {lo:g}, got {x:g}")
        if hi is not None and x > hi:
            raise ConfigError(key, f"must be <= {hi:g}, got {x:g}")
        return x

    return check


def integer(lo: int | None = None) -> Checker:
    def check(key: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(key, f"must be an integer, got {type(v).__name__} {v!r}")
        if lo is not None and v < lo:
            raise ConfigError(key, f"must be >= {lo}, got {v}")
        return int(v)

    return check


def boolean() -> Checker:
    def check(key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise ConfigError(key, f"must be true or false, got {v!r}")
        return v

    return check


def string(choices: tuple[str, ...] | None = None) -> Checker:
    def check(key: str, v: Any) -> str:
        if not isinstance(v, str):
            raise ConfigError(key, f"must be a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(key, f"must be one of {', '.join(choices)}; got {v!r}")
        return v

    return check


def real_or_list(lo: float | None = None, *, strict_lo: bool = False) -> Checker:
    """A number or a non-empty list of numbers (per joint or per dimension)."""
    scalar = real(lo, strict_lo=strict_lo)

    def check(key: str, v: Any) -> float | list[float]:
        if isinstance(v, list):
            if not v:
                raise ConfigError(key, "must not be an empty list")
            return [scalar(f"{key}[{i}]", x) for i, x in enumerate(v)]
        return scalar(key, v)

    return check


def vector() -> Checker:
    def check(key: str, v: Any) -> list[float]:
        if not isinstance(v, list) or not v:
            raise ConfigError(key, f"must be a non-empty list of numbers, got {v!r}")
        return [_number(x, f"{key}[{i}]") for i, x in enumerate(v)]

    return check


def matrix() -> Checker:
    """A rectangular list of lists of numbers."""

    def check(key: str, v: Any) -> list[list[float]]:
        if not isinstance(v, list) or not v or not all(isinstance(row, list) for row in v):
            raise ConfigError(key, "must be a non-empty list of rows (a list of lists of numbers)")
        rows = [[_number(x, f"{key}[{i}][{j}]") for j, x in enumerate(row)]
                for i, row in enumerate(v)]
        if len({len(r) for r in rows}) != 1 or not rows[0]:
            raise ConfigError(key, f"rows must all have the same non-zero length, got "
                                   f"{[len(r) for r in rows]}")
        return rows

    return check


def vector_or_matrix() -> Checker:
    """One vector shared by all agents, or one row per agent."""
    vec, mat = vector(), matrix()

    def check(key: str, v: Any) -> list:
        if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
            return mat(key, v)
        return vec(key, v)

    return check


def edges() -> Checker:
    def check(key: str, v: Any) -> list[list[float]]:
        if not isinstance(v, list):
            raise ConfigError(key, "must be a list of [source, target, weight] triples")
        out = []
        for k, e in enumerate(v):
            if not isinstance(e, list) or len(e) not in (2, 3):
                raise ConfigError(f"{key}[{k}]", f"must be [source, target] or "
                                                 f"[source, target, weight], got {e!r}")
            src = integer(0)(f"{key}[{k}][0]", e[0])
            dst = integer(0)(f"{key}[{k}][1]", e[1])
            w = _number(e[2], f"{key}[{k}][2]") if len(e) == 3 else 1.0
            out.append([src, dst, w])
        return out

    return check


def schedule() -> Checker:
    """A switching topology: a non-empty list of ``{edges = [[s, t(, w)], ...], dwell = s}``."""
    edge_list = edges()

    def check(key: str, v: Any) -> list[dict[str, Any]]:
        if not isinstance(v, list) or not v:
            raise ConfigError(key, "must be a non-empty list of {edges = [[source, target], "
                                   "...], dwell = seconds}")
        out = []
        for k, item in enumerate(v):
            where = f"{key}[{k}]"
            if not isinstance(item, Mapping) or set(item) != {"edges", "dwell"}:
                raise ConfigError(where, f"must be a table {{edges = [...], dwell = s}}, got "
                                         f"{item!r}")
            dwell = real(0.0, strict_lo=True)(f"{where}.dwell", item["dwell"])
            out.append({"edges": edge_list(f"{where}.edges", item["edges"]), "dwell": dwell})
        return out

    return check


def path_list() -> Checker:
    def check(key: str, v: Any) -> list[str]:
        if isinstance(v, str):
            return [v]
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise ConfigError(key, "must be a URDF path or a non-empty list of URDF paths")
        return list(v)

    return check


def window() -> Checker:
    def check(key: str, v: Any) -> list[float] | None:
        if isinstance(v, str) and v == "last_third":
            return None
        if not isinstance(v, list) or len(v) != 2:
            raise ConfigError(key, f"must be [t_a, t_b] in seconds or \"last_third\", got {v!r}")
        a, b = (_number(x, f"{key}[{i}]") for i, x in enumerate(v))
        if not 0 <= a < b:
            raise ConfigError(key, f"needs 0 <= t_a < t_b, got [{a:g}, {b:g}]")
        return [a, b]

    return check


def or_literal(check: Checker, *literals: str) -> Checker:
    """``check``, or one of the given strings (e.g. "orbit", "ready")."""

    def wrapped(key: str, v: Any) -> Any:
        if isinstance(v, str) and v in literals:
            return v
        try:
            return check(key, v)
        except ConfigError as exc:
            alternatives = " or ".join(repr(x) for x in literals)
            raise ConfigError(exc.key, f"{exc.detail} (or {alternatives})") from None

    return wrapped


def string_or_list() -> Checker:
    def check(key: str, v: Any) -> list[str]:
        if isinstance(v, str):
            return [v]
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise ConfigError(key, "must be a name or a non-empty list of names")
        return list(v)

    return check


def int_list(lo: int = 1) -> Checker:
    one = integer(lo)

    def check(key: str, v: Any) -> list[int]:
        if not isinstance(v, list) or not v:
            raise ConfigError(key, f"must be a non-empty list of integers, got {v!r}")
        return [one(f"{key}[{i}]", x) for i, x in enumerate(v)]

    return check


def joint_table() -> Checker:
    def check(key: str, v: Any) -> dict[str, float]:
        if not isinstance(v, Mapping):
            raise ConfigError(key, "must be a table of joint name = value")
        return {str(k): _number(x, f"{key}.{k}") for k, x in v.items()}

    return check


# --- the schema ---------------------------------------------------------------------------
#: section -> key -> (checker, default). A default of ``REQUIRED`` must be given.
REQUIRED = object()

SCHEMA: dict[str, dict[str, tuple[Checker, Any]]] = {
    "scenario": {
        "name": (string(), "custom"),
        "description": (string(), ""),
    },
    "robots": {
        "urdf": (path_list(), None),
        "name": (string_or_list(), None),
        "agents": (integer(1), None),
        "heterogeneity": (real(0.0, 0.95), 0.0),
        "payload": (real(0.0), 0.0),
        "lock": (joint_table(), None),
        "lock_pattern": (string(), DEFAULT_LOCK_PATTERN),
        "chain": (string(), None),
    },
    "leader": {
        "A0": (matrix(), None),
        "chi0": (vector(), None),
        "nominal": (or_literal(vector(), "ready"), "ready"),
        "amplitude": (or_literal(real_or_list(0.0, strict_lo=True), AUTO), AUTO),
        "frequency": (or_literal(real(0.0, strict_lo=True), AUTO), AUTO),
        "harmonics": (int_list(1), None),
        "phase": (vector(), None),
        "time_offset": (real(), 0.0),
    },
    "graph": {  # SPEC sections 2 and 8
        "edges": (edges(), None),
        "period": (real(0.0), 0.0),  # [s] between message exchanges; 0: continuous
        "loss": (real(0.0), 0.0),  # per edge and exchange, in [0, 1)
        "hold": (string(("predict", "zero_order")), "predict"),
        "timeout": (real(0.0, strict_lo=True), 1.0),  # [s]: older held values are absent
        "schedule": (schedule(), None),  # [{edges = [...], dwell = s}, ...], cycled
    },
    "estimator": {
        "beta1": (real(0.0, strict_lo=True), 1.0),
        "beta2": (real(0.0, strict_lo=True), 1.0),
        "initial": (string((AUTO, "zero", "own_position")), AUTO),
    },
    "controller": {
        "mode": (string(("adaptive", "frozen", "pd")), "adaptive"),
        "lambda": (or_literal(real(0.0, strict_lo=True), AUTO), AUTO),
        "K": (or_literal(real_or_list(0.0, strict_lo=True), AUTO), AUTO),
        "Gamma": (or_literal(real_or_list(0.0, strict_lo=True), AUTO), AUTO),
        "sigma": (or_literal(real_or_list(0.0), AUTO), AUTO),
        "reference_velocity": (string(("estimator_derivative", "xhat2")), "estimator_derivative"),
        # The actuators' largest |tau| [N m]: "urdf" (each joint's effort limit), a number
        # or one per joint, or "none"; the plant clips, the learner is not told.
        "torque_limit": (or_literal(real_or_list(0.0, strict_lo=True), "none", "urdf"),
                         "none"),
    },
    "network": {
        "type": (string(("auto", "lattice", "trajectory")), "auto"),
        "nodes": (integer(2), 4),
        "lower": (or_literal(real_or_list(), "orbit"), "orbit"),
        "upper": (or_literal(real_or_list(), "orbit"), "orbit"),
        "margin": (real(0.0), 0.2),
        "eta": (or_literal(real_or_list(0.0, strict_lo=True), AUTO), AUTO),
        "width": (or_literal(real(0.0, strict_lo=True), AUTO), AUTO),
        "spacing": (or_literal(real(0.0, strict_lo=True), AUTO), AUTO),
        "max_neurons": (integer(1), 1000),
        "cutoff": (real(0.0, strict_lo=True), 4.0),
        "scale": (or_literal(real_or_list(0.0, strict_lo=True), "orbit"), "orbit"),
    },
    "initial": {
        "q": (vector_or_matrix(), None),
        "dq": (vector_or_matrix(), None),
    },
    "simulation": {
        "duration": (real(0.0, strict_lo=True), 300.0),
        "dt": (or_literal(real(0.0, strict_lo=True), AUTO), AUTO),
        "record_rate": (real(0.0, strict_lo=True), 100.0),
        "seed": (integer(0), 0),
        "divergence_bound": (real(0.0, strict_lo=True), 1e3),
        "processes": (or_literal(integer(1), AUTO), AUTO),
    },
    "learning": {
        "window": (window(), "last_third"),
        "consolidation": (string(("best", "mean")), "best"),
    },
    "environment": {  # SPEC section 7; the plant only
        "preset": (string(ENVIRONMENT_PRESETS), "air"),
        "fluid_density": (real(0.0, strict_lo=True), 1000.0),  # [kg/m^3]
        "surface": (or_literal(real(), "none"), "none"),  # free-surface height z [m]
        "link_density": (real(0.0, strict_lo=True), 2700.0),  # [kg/m^3]
        "drag_coefficient": (real(0.0), 1.0),
        "joint_friction": (boolean(), False),
        "noise_q": (real(0.0), 0.0),  # [rad], standard deviation
        "noise_dq": (real(0.0), 0.0),  # [rad/s]
    },
    "metrics": {
        "settling_threshold": (real(0.0, strict_lo=True), 1e-3),
        "transient": (real(0.0), 50.0),
        "tolerance": (real(0.0, strict_lo=True), 0.05),
    },
}


def learning_window(window: list[float] | None, duration: float) -> tuple[float, float]:
    """``learning.window`` as (t_a, t_b) [s]: as given, or the last third of the run (None,
    the default "last_third")."""
    if window is None:
        return 2.0 * duration / 3.0, duration
    return float(window[0]), float(window[1])


#: Top-level keys that are not sections: the run's timeline (:mod:`cdl_el.events`).
TOP_LEVEL = ("events",)


def _suggest(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    return f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(options)}"


def require_urdf_file(path: str | Path, key: str) -> None:
    """Refuse a URDF path that is not a file, naming ``key`` (a config key or an option):
    checked with the config, before the robots (and Pinocchio) are loaded."""
    if not Path(path).is_file():
        raise ConfigError(key, f"URDF file '{path}' does not exist; check the path")


def validate(raw: Mapping[str, Any], base_dir: Path | None = None) -> dict[str, Any]:
    """Check ``raw`` against :data:`SCHEMA`, fill in defaults, resolve URDF paths.

    Args:
        raw: The parsed TOML document.
        base_dir: Directory relative URDF paths are taken from (the config file's).

    Returns:
        A new, fully resolved config dict (no missing keys).
    """
    if not isinstance(raw, Mapping):
        raise ConfigError("", "the config must be a TOML table")
    out: dict[str, Any] = {}
    for section in raw:
        if section in TOP_LEVEL:
            continue
        if section not in SCHEMA:
            raise ConfigError(str(section), "unknown section" + _suggest(
                str(section), [*SCHEMA, *TOP_LEVEL]))
    for section, fields in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, Mapping):
            raise ConfigError(section, f"must be a table, got {type(given).__name__}")
        for key in given:
            if key not in fields:
                raise ConfigError(f"{section}.{key}", "unknown key" + _suggest(str(key),
                                                                             list(fields)))
        resolved = {}
        for key, (check, default) in fields.items():
            dotted = f"{section}.{key}"
            if key in given:
                resolved[key] = check(dotted, given[key])
            elif default is REQUIRED:
                raise ConfigError(dotted, "is required")
            else:
                resolved[key] = copy.deepcopy(default)
        out[section] = resolved
    # A fluid parameter set (to other than its default) outside the water is a mistake; a
    # resolved config, which lists every default, reads back.
    env_given = raw.get("environment", {})
    fluid_given = [k for k in FLUID_KEYS
                   if k in env_given and out["environment"][k] != SCHEMA["environment"][k][1]]
    if fluid_given and out["environment"]["preset"] != "underwater":
        raise ConfigError(f"environment.{fluid_given[0]}", "acts only under water; add "
                                                           "--environment underwater (or "
                                                           "environment.preset = "
                                                           "\"underwater\")")
    if out["learning"]["window"] == "last_third":
        out["learning"]["window"] = None
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    if out["robots"]["urdf"] is not None:
        out["robots"]["urdf"] = [str((base / p).resolve()) if not Path(p).is_absolute() else p
                                 for p in out["robots"]["urdf"]]
        for path in out["robots"]["urdf"]:
            require_urdf_file(path, "robots.urdf")
    _check_consistency(out)
    from cdl_el.events import validate_events

    out["events"] = validate_events(raw.get("events"), out["simulation"]["duration"],
                                    out["robots"]["agents"])
    return out


def _check_consistency(cfg: dict[str, Any]) -> None:
    """Cross-key checks that need no robot model."""
    urdfs, names = cfg["robots"]["urdf"], cfg["robots"]["name"]
    if (urdfs is None) == (names is None):
        raise ConfigError("robots.urdf", "give exactly one of robots.urdf (URDF files) and "
                                         "robots.name (example-robot-data arms)")
    sources = urdfs if urdfs is not None else names
    which = "robots.urdf" if urdfs is not None else "robots.name"
    agents = cfg["robots"]["agents"]
    if agents is None:
        cfg["robots"]["agents"] = len(sources)
    elif len(sources) not in (1, agents):
        raise ConfigError("robots.agents", f"is {agents} but {which} lists {len(sources)} "
                                           "entries; give one, or one per agent")
    if (cfg["leader"]["A0"] is None) != (cfg["leader"]["chi0"] is None):
        raise ConfigError("leader.A0", "give both leader.A0 and leader.chi0, or neither (a "
                                       "periodic leader from leader.nominal/amplitude/frequency)")
    g = cfg["graph"]
    if not g["loss"] < 1.0:
        raise ConfigError("graph.loss", f"must be in [0, 1) (a probability per edge and "
                                        f"exchange), got {g['loss']:g}")
    if g["loss"] > 0 and g["period"] == 0:
        raise ConfigError("graph.loss", "needs sampled messages: set graph.period (e.g. "
                                        "--set graph.period=0.01)")
    check_timing(cfg)


def check_timing(cfg: dict[str, Any]) -> None:
    """The step fits the record period and the duration (skipped while dt is "auto"; the
    design step resolves it and checks again)."""
    sim = cfg["simulation"]
    if sim["dt"] == AUTO:
        return
    stride = 1.0 / (sim["record_rate"] * sim["dt"])
    if stride < 1 - 1e-9 or abs(stride - round(stride)) > 1e-6 * stride:
        raise ConfigError("simulation.record_rate", f"1 / (record_rate * dt) = {stride:g} "
                                                    "must be a whole number of steps")
    steps = sim["duration"] / sim["dt"]
    if abs(steps - round(steps)) > 1e-6 * steps:
        raise ConfigError("simulation.duration", "must be a whole number of steps dt")
    period = cfg["graph"]["period"]
    if period > 0:
        ratio = period / sim["dt"]
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            fix = max(1, round(ratio)) * sim["dt"]
            raise ConfigError("graph.period", f"{period:g} s is not a whole multiple of "
                                              f"simulation.dt = {sim['dt']:g} s; use e.g. "
                                              f"--set graph.period={fix:g}")
    win = cfg["learning"]["window"]
    if win is not None and win[1] > sim["duration"] + 1e-9:
        raise ConfigError("learning.window", f"[{win[0]:g}, {win[1]:g}] ends after the run "
                                             f"(duration {sim['duration']:g} s)")


def load(path: str | Path) -> dict[str, Any]:
    """Read and validate a TOML config file."""
    return validate(read_raw(path), base_dir=Path(path).parent)


#: Agents of an arm scenario when --agents is not given.
ARM_AGENTS = 5


def arm_preset(arm: str, agents: int | None = None) -> dict[str, Any]:
    """The raw config of the generic arm scenario (``--urdf`` / ``--robot`` without CONFIG):
    ``agents`` copies of one arm following a periodic leader around its ready pose, with
    every designable key left "auto" (gains, step, leader, network, estimator start), so the
    design step (:mod:`cdl_el.design`) fills them in from the arm's URDF."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", arm).strip("._") or "arm"
    count = ARM_AGENTS if agents is None else agents
    return {
        "scenario": {"name": name,
                     "description": f"{count} {arm} arms, gains, step, leader and network "
                                    "designed from the URDF"},
        "robots": {"agents": count},
    }


def bundled_config_path(name: str = DEFAULT_SCENARIO) -> Path:
    """Path of a scenario shipped inside the package (``cdl_el/data/configs/NAME.toml``)."""
    path = Path(str(resources.files("cdl_el") / "data" / "configs" / f"{name}.toml"))
    if not path.is_file():
        raise ConfigError("", f"no bundled scenario '{name}'; available: "
                              f"{', '.join(bundled_scenarios())}")
    return path


def resolve_config_path(name: str | Path | None) -> Path:
    """A TOML file, or the bundled scenario of that name (None: the paper's)."""
    if name is None:
        return bundled_config_path()
    path = Path(name)
    if path.suffix == ".toml" or path.exists():
        return path
    return bundled_config_path(str(name))


def bundled_scenarios() -> list[str]:
    folder = Path(str(resources.files("cdl_el") / "data" / "configs"))
    return sorted(p.stem for p in folder.glob("*.toml"))


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` from ``--set``: the value is parsed as a TOML value, else a string."""
    if "=" not in text:
        raise ConfigError("", f"--set expects KEY=VALUE, got '{text}'")
    key, value = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


def apply_override(raw: dict[str, Any], key: str, value: Any) -> None:
    """Set dotted ``key`` (``section.name``, or a top-level key such as ``events``) in a raw
    config dict."""
    if key in TOP_LEVEL:
        raw[key] = value
        return
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(key, "--set keys are 'section.key', e.g. controller.lambda")
    section, name = parts
    if section not in SCHEMA:
        raise ConfigError(key, "unknown section" + _suggest(section, list(SCHEMA)))
    if name not in SCHEMA[section]:
        raise ConfigError(key, "unknown key" + _suggest(name, list(SCHEMA[section])))
    raw.setdefault(section, {})[name] = value


def read_raw(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file without validating it (for applying overrides first)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("", f"config file '{path}' does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"config file '{path}' is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError("", f"config file '{path}' is not UTF-8 text") from None


def to_toml(cfg: Mapping[str, Any]) -> str:
    """Serialise a resolved config (``None`` values are omitted, meaning 'default')."""
    import tomli_w

    def strip(d: Mapping[str, Any]) -> dict[str, Any]:
        def one(v: Any) -> Any:
            if isinstance(v, Mapping):
                return strip(v)
            if isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v):
                return [strip(x) for x in v]  # an array of tables ([[events]])
            return v

        return {k: one(v) for k, v in d.items() if v is not None}

    data = strip(cfg)
    text = tomli_w.dumps(data)
    # tomli-w puts every array element on its own line (16 lines for a 4 x 4 matrix). Put
    # arrays of numbers and booleans on one line each, so a matrix reads row by row; the
    # result must parse back to the same data.
    compact = _INNERMOST_SCALAR_ARRAY.sub(
        lambda m: "[" + ", ".join(_ARRAY_ITEM.findall(m.group(0))) + "]", text)
    try:
        same = tomllib.loads(compact) == tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        same = False
    return compact if same else text


# A multi-line array whose items are all numbers or booleans (no nested brackets or quotes).
_INNERMOST_SCALAR_ARRAY = re.compile(r"\[\n(?:[ \t]*[-+0-9.eEinfatrulsn_]+,\n)+[ \t]*\]")
_ARRAY_ITEM = re.compile(r"^[ \t]*([^,\n]+),$", re.MULTILINE)
