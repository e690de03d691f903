"""The learner: layer 1 (estimator), layer 2 (controller, RBF networks), the learned-model
format and their compiled kernels. Nothing here imports Pinocchio or :mod:`cdl_el.world`:
the learner sees only its own q, q', its estimator state and its neighbours' messages."""
