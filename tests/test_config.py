"""Configs are validated key by key with messages that name the key."""

from __future__ import annotations

import filecmp
from pathlib import Path

import pytest

from cdl_el import config
from cdl_el.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def paper_raw() -> dict:
    return config.read_raw(config.bundled_config_path())


def test_bundled_config_is_the_repository_config():
    """configs/paper_2dof.toml and the package's bundled copy are the same file."""
    assert filecmp.cmp(REPO / "configs" / "paper_2dof.toml", config.bundled_config_path(),
                       shallow=False)


def test_paper_config_holds_the_paper_parameters():
    """Every parameter of the paper's scenario is in the config (SPEC sections 1-4)."""
    cfg = config.load(config.bundled_config_path())
    assert len(cfg["robots"]["urdf"]) == 5
    assert all(Path(p).is_file() for p in cfg["robots"]["urdf"])
    assert cfg["leader"]["chi0"] == [0.0, 0.8, 0.8, 0.0]
    c = cfg["controller"]
    assert (c["Gamma"], c["K"], c["sigma"], c["lambda"]) == (10.0, 10.0, 0.001, 2.0)
    n = cfg["network"]
    assert (n["nodes"], n["lower"], n["upper"], n["eta"]) == (4, -1.2, 1.2, 0.8)
    assert cfg["simulation"]["duration"] == 300.0 and cfg["simulation"]["dt"] == 0.001
    assert cfg["initial"]["q"][1] == [0.3, 0.5]


@pytest.mark.parametrize(
    "mutate, key, phrase",
    [
        (lambda r: r["controller"].update(lamda=2.0), "controller.lamda", "did you mean 'lambda'"),
        (lambda r: r.update(simulaton={}), "simulaton", "did you mean 'simulation'"),
        (lambda r: r["controller"].update(Gamma="ten"), "controller.Gamma", "must be a number"),
        (lambda r: r["simulation"].update(dt=-1e-3), "simulation.dt", "must be > 0"),
        (lambda r: r["network"].update(nodes=1.5), "network.nodes", "must be an integer"),
        (lambda r: r["leader"].update(A0=[[0, 1], [1]]), "leader.A0", "same non-zero length"),
        (lambda r: r["learning"].update(window=[250.0, 400.0]), "learning.window",
         "ends after the run"),
        (lambda r: r["robots"].pop("urdf"), "robots.urdf", "give exactly one of"),
        (lambda r: r["controller"].update(mode="fast"), "controller.mode", "must be one of"),
    ],
)
def test_bad_values_name_the_key(mutate, key, phrase):
    """Unknown keys (with a suggestion), wrong types and out-of-range values."""
    raw = paper_raw()
    mutate(raw)
    with pytest.raises(ConfigError, match=phrase) as info:
        config.validate(raw, config.bundled_config_path().parent)
    assert info.value.key == key


def test_override_parsing():
    """--set values are TOML values; keys are checked."""
    assert config.parse_override("controller.lambda=4") == ("controller.lambda", 4)
    assert config.parse_override("initial.dq=[0.1, 0]") == ("initial.dq", [0.1, 0])
    raw = paper_raw()
    config.apply_override(raw, "controller.lambda", 4.0)
    assert config.validate(raw, config.bundled_config_path().parent)["controller"]["lambda"] == 4
    with pytest.raises(ConfigError, match="did you mean 'sigma'"):
        config.apply_override(raw, "controller.sigmaa", 1.0)


def test_resolved_config_round_trips(tmp_path):
    """The resolved config written to a run reloads to the same resolved config."""
    from cdl_el.scenario import build

    given = config.load(config.bundled_config_path())
    cfg = build(given).config
    path = tmp_path / "config.toml"
    path.write_text(config.to_toml(cfg))
    again = config.load(path)
    assert build(again).config == cfg == again


def test_resolved_config_writes_matrices_row_by_row():
    """Numeric arrays are written one per line (a 4 x 4 A0 takes four lines, not 16), and the
    compact text parses back to exactly the data."""
    import tomllib

    cfg = config.load(config.bundled_config_path())
    text = config.to_toml(cfg)
    assert "    [0.0, 0.0, 1.0, 0.0],\n    [0.0, 0.0, 0.0, 1.0],\n" in text
    assert "chi0 = [0.0, 0.8, 0.8, 0.0]\n" in text
    data = tomllib.loads(text)
    assert data["leader"]["A0"] == [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                                    [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]]
    assert data["graph"]["edges"][0] == [0, 1, 1.0]
    assert data["robots"]["urdf"] == [str(p) for p in cfg["robots"]["urdf"]]


def test_build_does_not_mutate_its_input():
    """scenario.build resolves a copy: the validated config it is given stays as it was
    (no "auto" replaced, no defaults written into it)."""
    import copy

    from cdl_el.scenario import build

    raw = config.arm_preset("ur5", 2)
    raw["robots"]["name"] = "ur5"
    given = config.validate(raw)
    before = copy.deepcopy(given)
    resolved = build(given).config
    assert given == before
    assert given["controller"]["K"] == "auto" and isinstance(resolved["controller"]["K"], list)
