"""A learned model's predictions: ``predict_all`` gives every model's own ``predict``, bit
for bit, and evaluates the features once for models that share their centres and widths."""

from __future__ import annotations

import numpy as np

from cdl_el.learner import learned
from cdl_el.learner.rbf import LatticeRBF


def _models(rng: np.random.Generator) -> list[learned.LearnedModel]:
    """Agents 1-3 on the paper's lattice (equal centres and widths, each its own copy);
    agent 6 on a lattice of the same size over other bounds (other centres), agent 7 on the
    paper's centres with other widths, agent 4 with centres of its own, then agent 5 on the
    paper's lattice again."""
    def on(net: LatticeRBF, agent: int) -> learned.LearnedModel:
        return learned.from_network(net, rng.normal(size=(net.num_neurons, 2)), agent=agent)

    paper = LatticeRBF(4)
    own = learned.LearnedModel(centers=rng.uniform(-1, 1, size=(40, 4)), eta=np.full(4, 0.7),
                               weights=rng.normal(size=(40, 2)), agent=4, network="trajectory")
    return [on(paper, 1), on(paper, 2), on(paper, 3), on(LatticeRBF(4, lower=-1.0, upper=1.0), 6),
            on(LatticeRBF(4, eta=0.6), 7), own, on(paper, 5)]


def test_predict_all_equals_each_models_predict_bit_for_bit():
    """On 300 random inputs: the same arrays as each model's predict, for lattice models
    (shared features) and a model with centres of its own between them."""
    rng = np.random.default_rng(7)
    models = _models(rng)
    q, dq = rng.uniform(-1, 1, size=(300, 2)), rng.uniform(-1, 1, size=(300, 2))
    got = learned.predict_all(models, q, dq)
    assert len(got) == len(models)
    for model, H in zip(models, got, strict=True):
        np.testing.assert_array_equal(H, model.predict(q, dq))
    assert learned.predict_all([], q, dq) == []


def test_predict_all_evaluates_shared_features_once(monkeypatch):
    """Features are evaluated once per run of models with equal centres and widths: agents
    1-3 share one evaluation; other centres of the same shape, the same centres with other
    widths, centres of its own and the paper's lattice after them each need their own."""
    rng = np.random.default_rng(8)
    models = _models(rng)
    calls = []
    original = learned.LearnedModel.features

    def counted(self, q, dq):
        calls.append(self.agent)
        return original(self, q, dq)

    monkeypatch.setattr(learned.LearnedModel, "features", counted)
    q, dq = rng.uniform(-1, 1, size=(50, 2)), rng.uniform(-1, 1, size=(50, 2))
    learned.predict_all(models, q, dq)
    assert calls == [1, 6, 7, 4, 5]


def test_predict_all_reads_centres_as_floats():
    """Integer centres and float centres with the same bytes are other values: each model
    gets its own features (as its own predict computes them), not the other's."""
    ints = np.arange(8, dtype=np.int64).reshape(4, 2)
    floats = ints.view(np.float64)  # the same bytes, read as (tiny) floats
    models = [learned.LearnedModel(centers=c, eta=np.ones(2), weights=np.ones((4, 1)))
              for c in (ints, floats)]
    q, dq = np.array([[0.5]]), np.array([[0.5]])
    got = learned.predict_all(models, q, dq)
    for model, H in zip(models, got, strict=True):
        np.testing.assert_array_equal(H, model.predict(q, dq))
    assert not np.array_equal(got[0], got[1])
