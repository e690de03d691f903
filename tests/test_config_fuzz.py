"""Property: the config loader accepts a config or raises the project's own error type.

Random and mutated configs go through :func:`cdl_el.config.validate` and
:func:`cdl_el.scenario.build` (robots loaded, leader, graph and network checked); any
exception other than :class:`cdl_el.errors.CdlError` is a bug.
"""

from __future__ import annotations

import copy

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdl_el import config
from cdl_el.errors import CdlError
from cdl_el.scenario import build

# Hundreds of generated configs built: the full suite.
pytestmark = pytest.mark.slow


BASE = config.read_raw(config.bundled_config_path())
BASE_DIR = config.bundled_config_path().parent

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
    st.text(max_size=8), st.sampled_from([0, 1, -1, 0.0, 1e-9, 1e9, float("inf")]),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=6),
                            st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=20,
)
key_names = st.one_of(
    st.sampled_from([(s, k) for s, fields in config.SCHEMA.items() for k in fields]),
    st.tuples(st.sampled_from(list(config.SCHEMA)), st.text(max_size=8)),
    st.tuples(st.text(max_size=8), st.text(max_size=8)),
)


def load(raw) -> None:
    try:
        cfg = config.validate(raw, BASE_DIR)
        build(cfg)
    except CdlError:
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(key_names, values), min_size=1, max_size=4))
def test_mutated_paper_config(mutations):
    """Setting random keys of the paper config to random values never crashes the loader."""
    raw = copy.deepcopy(BASE)
    for (section, key), value in mutations:
        table = raw.setdefault(section, {})
        if isinstance(table, dict):
            table[key] = value
        else:
            raw[section] = value
    load(raw)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(max_size=10), values, max_size=5))
def test_random_documents(raw):
    """Arbitrary TOML-like documents are refused with a CdlError (or accepted)."""
    load(raw)


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(sorted(config.SCHEMA)), values)
def test_whole_section_replaced(section, value):
    """A section replaced by any value is handled."""
    raw = copy.deepcopy(BASE)
    raw[section] = value
    load(raw)
