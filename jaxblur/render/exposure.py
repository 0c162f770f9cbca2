"""Exposure sampling: the moments' times and the sub-sample poses between them.

Moment i stands for the interval [t_i − 1/2N, t_i + 1/2N] of the exposure, sampled at
`substeps` sub-times on the piecewise-linear path through the moments' poses
(`sample_matrix`, `substep_poses`), so that a continuous exposure is modelled without the
ghosting of N discrete images; `substeps_for` picks how many from the blur.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

__all__ = ["moment_times", "sample_matrix", "substep_poses", "substeps_for"]


def moment_times(moments: int) -> np.ndarray:
    """t_i = (i − ½)/N, i = 1..N: the moments as fractions of the exposure."""
    return (np.arange(moments) + 0.5) / moments


def sample_matrix(moments: int, substeps: int) -> np.ndarray:
    """W (N·S, N): sub-sample poses = W @ moment poses (exposure integration).

    Moment i stands for [t_i − 1/2N, t_i + 1/2N]; its S sub-times are spread evenly in
    it, and the pose at a sub-time is linear between the two nearest moments
    (extrapolated linearly beyond the first and last).
    """
    n, s = int(moments), int(substeps)
    if n < 1 or s < 1:
        raise ValueError(f"`sample_matrix` needs moments ≥ 1 and substeps ≥ 1, got {n}, {s}")
    W = np.zeros((n * s, n))
    for i in range(n):
        for j in range(s):
            x = i + (j + 0.5) / s - 0.5  # fractional moment index
            if n == 1:
                W[i * s + j, 0] = 1.0
                continue
            k = int(np.clip(np.floor(x), 0, n - 2))
            a = x - k
            W[i * s + j, k] += 1.0 - a
            W[i * s + j, k + 1] += a
    return W


def substep_poses(
    r: Float[ArrayLike, "N 3"], D: Float[ArrayLike, "N 3"], substeps: int
) -> tuple[Float[Array, "M 3"], Float[Array, "M 3"]]:
    """The N·S sub-sample poses of the exposure integration (see `sample_matrix`)."""
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    W = jnp.asarray(sample_matrix(r.shape[0], substeps), dtype=r.dtype)
    return W @ r, W @ D


def substeps_for(blur_px_per_moment: float, max_step_px: float = 0.5) -> int:
    """Sub-samples per moment so that the dot moves ≤ `max_step_px` between samples,
    rounded up to 2^k or 3·2^k (few distinct values, so few recompilations; powers of two
    alone oversample by up to 2×, and each sub-sample is a share of every LM step)."""
    need = max(1.0, float(blur_px_per_moment) / max_step_px)
    k = 2 ** math.floor(math.log2(need))
    # The smallest of 1, 2, 3, 4, 6, 8, 12, … ≥ need (3k // 2 is 1 for k = 1: skipped).
    return next(s for s in (k, 3 * k // 2, 2 * k) if s >= need)
