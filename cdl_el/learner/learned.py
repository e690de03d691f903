"""The learned model of one agent: ``Hhat(q, q') = Wbar^T S(Z)``, saved and reloaded.

File format ``learned/agent_<i>.npz`` (format version :data:`FORMAT_VERSION`), in raw
units so that any tool with NumPy can evaluate it:

    centers (P, d)      RBF centres, d = 2n, Z = concat(q, dq)  [rad, rad/s]
    eta                 widths, broadcastable to (P, d) (scalar, (d,), (P, 1) or (P, d))
    weights (P, n)      Wbar: column j predicts joint j's torque [N m]
    input               the string "q,dq"
    S_k(Z) = exp(-sum_d ((Z_d - centers_kd) / eta_kd)^2),  Hhat(Z) = weights^T S(Z)

plus metadata: ``format_version``, ``robot`` (URDF robot name), ``urdf``, ``dof``,
``agent``, ``window`` ([t_a, t_b] of the average), ``network`` (``"lattice"`` with
``nodes``, ``lower``, ``upper``; or ``"trajectory"`` with ``scale``, ``width``,
``spacing``, ``cutoff``, ``max_neurons``).

Learner side: this module never imports the plant.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cdl_el.errors import LearnedModelError
from cdl_el.learner.features import INPUT_LAYOUT, gaussian_features, pack_z
from cdl_el.npz import write_npz

if TYPE_CHECKING:
    from cdl_el.learner.rbf import LatticeRBF, TrajectoryRBF

FORMAT_VERSION = 1


@dataclass
class LearnedModel:
    """A saved Hhat of one agent (see module docstring for the meaning of each field)."""

    centers: NDArray
    eta: NDArray
    weights: NDArray
    robot: str = ""
    urdf: str = ""
    agent: int = 0
    window: tuple[float, float] = (0.0, 0.0)
    network: str = "lattice"
    meta: dict = field(default_factory=dict)
    input: str = INPUT_LAYOUT
    format_version: int = FORMAT_VERSION

    @property
    def dof(self) -> int:
        return self.weights.shape[1]

    @property
    def num_neurons(self) -> int:
        return self.weights.shape[0]

    def features(self, q: ArrayLike, dq: ArrayLike) -> NDArray:
        """S(Z), Z = (q, q'), for (T, n) or (n,) inputs: (T, P) (T = 1 for a single pose).
        NumPy alone."""
        return gaussian_features(np.atleast_2d(pack_z(q, dq)), self.centers, self.eta)

    def predict(self, q: ArrayLike, dq: ArrayLike) -> NDArray:
        """Hhat(q, dq) = Wbar^T S(Z), Z = (q, q'), for (T, n) or (n,) inputs: (T, n) [N m]
        (T = 1 for a single pose). NumPy alone."""
        return self.features(q, dq) @ self.weights

    def save(self, path: str | Path) -> None:
        write_npz(
            path, dict(centers=self.centers, eta=self.eta, weights=self.weights,
            input=np.array(self.input), format_version=np.array(self.format_version),
            robot=np.array(self.robot), urdf=np.array(self.urdf), dof=np.array(self.dof),
            agent=np.array(self.agent), window=np.array(self.window, dtype=float),
            network=np.array(self.network),
            **{k: np.asarray(v) for k, v in self.meta.items()}),
        )


def predict_all(models: Sequence[LearnedModel], q: ArrayLike, dq: ArrayLike) -> list[NDArray]:
    """Every model's :meth:`~LearnedModel.predict` at the same inputs (T, n), (T, n) [N m].

    Models with equal centres and widths (a lattice's, the same for every agent) share one
    evaluation of the features S(Z), the (T, P) exponentials that cost far more than the
    product with each model's weights: the same numbers as each model's own predict, for
    about the cost of one when a thousand agents are set against the same orbit.
    """
    out = []
    # Only the last features are kept: a trajectory network's agents each have centres of
    # their own, and all their (T, P) features at once could take gigabytes.
    key, S = None, None
    for model in models:
        # As gaussian_features reads them: the same bytes of another dtype are other values.
        centers = np.asarray(model.centers, dtype=float)
        eta = np.asarray(model.eta, dtype=float)
        this = (centers.shape, centers.tobytes(), eta.shape, eta.tobytes())
        if this != key:
            key, S = this, model.features(q, dq)
        out.append(S @ model.weights)
    return out


def from_network(network: LatticeRBF | TrajectoryRBF, weights: NDArray,
                 centers: NDArray | None = None, **meta) -> LearnedModel:
    """A learned model: the lattice's centres, or an agent's own ``centers`` (P, d) for a
    trajectory network; ``weights`` (P, n) (extra slots beyond P are dropped)."""
    if network.kind == "lattice":
        extra = {"nodes": network.nodes, "lower": network.lower, "upper": network.upper}
        centers = network.centers()
    else:
        extra = {"scale": network.scale, "width": network.width, "spacing": network.spacing,
                 "cutoff": network.cutoff, "max_neurons": network.max_neurons}
        centers = np.asarray(centers, dtype=float)
    weights = np.asarray(weights, dtype=float)[: len(centers)]
    return LearnedModel(centers=centers, eta=network.eta.copy(), weights=weights,
                        network=network.kind, meta=extra, **meta)


def load(path: str | Path) -> LearnedModel:
    """Read ``agent_<i>.npz``; raises :class:`LearnedModelError` on a bad or unknown file."""
    path = Path(path)
    if not path.is_file():
        raise LearnedModelError(f"learned model '{path}' does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as exc:
        raise LearnedModelError(f"learned model '{path}' is not a readable .npz: {exc}") from None
    version = int(data.get("format_version", 0))
    if version > FORMAT_VERSION:
        raise LearnedModelError(f"learned model '{path}' has format version {version}, newer "
                                f"than this cdl-el reads ({FORMAT_VERSION}); upgrade cdl-el")
    for key in ("centers", "eta", "weights"):
        if key not in data:
            raise LearnedModelError(f"learned model '{path}' lacks the field '{key}'")
    layout = str(data.get("input", INPUT_LAYOUT))
    if layout != INPUT_LAYOUT:
        raise LearnedModelError(f"learned model '{path}' has input layout '{layout}'; "
                                f"only '{INPUT_LAYOUT}' is supported")
    centers, weights = data["centers"].astype(float), data["weights"].astype(float)
    if centers.ndim != 2 or weights.ndim != 2 or centers.shape[0] != weights.shape[0]:
        raise LearnedModelError(f"learned model '{path}': centers {centers.shape} and weights "
                                f"{weights.shape} must be (P, d) and (P, n)")
    eta = data["eta"].astype(float)
    try:
        np.broadcast_shapes(eta.shape, centers.shape)
    except ValueError:
        raise LearnedModelError(f"learned model '{path}': field 'eta' of shape {eta.shape} does "
                                f"not broadcast to centers {centers.shape}") from None
    if not (np.all(np.isfinite(weights)) and np.all(np.isfinite(centers))
            and np.all(np.isfinite(eta)) and np.all(eta > 0)):
        raise LearnedModelError(f"learned model '{path}': centers, eta or weights hold "
                                "non-finite values (or eta <= 0)")
    if centers.shape[1] != 2 * weights.shape[1]:
        raise LearnedModelError(f"learned model '{path}': input dimension {centers.shape[1]} "
                                f"is not 2 x dof = {2 * weights.shape[1]}")
    known = {"centers", "eta", "weights", "input", "format_version", "robot", "urdf", "dof",
             "agent", "window", "network"}
    return LearnedModel(
        centers=centers, eta=eta, weights=weights,
        robot=str(data.get("robot", "")), urdf=str(data.get("urdf", "")),
        agent=int(data.get("agent", 0)),
        window=tuple(np.asarray(data.get("window", (0.0, 0.0)), dtype=float).tolist()),
        network=str(data.get("network", "lattice")), input=layout, format_version=version,
        meta={k: v for k, v in data.items() if k not in known},
    )


def check_compatible(model: LearnedModel, network: LatticeRBF | TrajectoryRBF, dof: int,
                     robot: str, source: str) -> None:
    """Refuse to reuse ``model`` in a run whose network, DOF or robot differs (names the field)."""
    if model.dof != dof:
        raise LearnedModelError(f"{source}: field 'dof' is {model.dof} but the run's robots "
                                f"have {dof} joints")
    if model.robot and robot and model.robot != robot:
        raise LearnedModelError(f"{source}: field 'robot' is '{model.robot}' but this agent "
                                f"is '{robot}'; reuse a run of the same robots")
    if model.network != network.kind:
        raise LearnedModelError(f"{source}: field 'network' is '{model.network}' but the run "
                                f"uses a '{network.kind}' network; set network.type to match")
    if network.kind == "trajectory":
        if model.centers.shape[1] != network.dim:
            raise LearnedModelError(f"{source}: field 'centers' is {model.centers.shape[1]}-D, "
                                    f"the run's network input is {network.dim}-D")
        if model.num_neurons > network.max_neurons:
            raise LearnedModelError(f"{source}: field 'centers' holds {model.num_neurons} "
                                    f"neurons, more than network.max_neurons = "
                                    f"{network.max_neurons}")
        if not np.allclose(np.broadcast_to(model.eta, (network.dim,)), network.eta):
            raise LearnedModelError(f"{source}: field 'eta' differs from the run's widths "
                                    "(network.width x network.scale)")
        return
    if model.num_neurons != network.num_neurons or model.centers.shape[1] != network.dim:
        raise LearnedModelError(
            f"{source}: field 'centers' has shape {model.centers.shape}, the run's network "
            f"has ({network.num_neurons}, {network.dim}); use the same [network] settings")
    if not np.allclose(model.centers, network.centers(), atol=1e-12):
        raise LearnedModelError(f"{source}: field 'centers' differs from the run's lattice; "
                                "use the same network.nodes/lower/upper")
    if not np.allclose(np.broadcast_to(model.eta, model.centers.shape),
                       np.broadcast_to(network.eta, model.centers.shape)):
        raise LearnedModelError(f"{source}: field 'eta' differs from network.eta of the run")
