"""The design parameters of layer 1 and layer 2 (SPEC sections 3-4), one value per joint
where the law has one per joint."""

from __future__ import annotations

from dataclasses import dataclass

from numpy.typing import NDArray


@dataclass(frozen=True)
class Gains:
    """Layer-1 and layer-2 design parameters (SPEC sections 3-4).

    Attributes:
        beta1, beta2: Estimator consensus gains [1/s].
        lam: lambda in r = e' + lambda e [1/s].
        K: Diagonal of the feedback gain, (n,) [N m s/rad].
        Gamma: Adaptation gain per joint (n,) (joint j's column of What).
        sigma: sigma-modification (leakage) coefficient per joint (n,); the weights of
            joint j leak at the rate Gamma_j sigma_j [1/s].
        use_xhat2: Reference velocity variant: xhat_i2 instead of d/dt xhat_i1.
    """

    beta1: float
    beta2: float
    lam: float
    K: NDArray
    Gamma: NDArray
    sigma: NDArray
    use_xhat2: bool = False
