"""The renderer: the SMP motion-blur model (paper eqs. 16–20) and the PMP baseline (eqs. 12–15).

One file per concept:

- `target` — the dot (`DotTarget`, eq. 17) and the photometry with the optics' PSF;
- `rays` — `RayGrid`, the viewing rays of a crop's pixels computed once (`make_ray_grid`),
  and the sizes of its evaluation patch and Jacobian ring (`patch_for`, `ring_for`);
- `exposure` — the moments' times and the sub-sample poses that integrate the exposure;
- `coverage` — one sharp image's per-pixel coverage (g of eq. 18) and its closed-form
  pose Jacobian;
- `smp` — the blurred image as the mean over the sub-samples (eqs. 19–20), with its block
  Jacobian behind a `jax.custom_jvp`;
- `pmp` — the homography-warp baseline.
"""

from .. import _config  # noqa: F401  (float64 before any array is made)
from .coverage import intersect_plane, pixel_coverage, sharp_coverage
from .exposure import moment_times, sample_matrix, substep_poses, substeps_for
from .pmp import pmp_coordinates, pmp_image
from .rays import RayGrid, make_ray_grid, patch_for, patch_shape, ring_for, ring_size
from .smp import (
    blurred_image,
    coverage_samples,
    mean_coverage,
    mean_coverage_jacobian,
    render_smp,
    sample_jacobian,
    sharp_image,
)
from .target import PSF_RADIUS, DotTarget, Photometry, psf_blur, psf_kernel

__all__ = [
    "DotTarget",
    "Photometry",
    "PSF_RADIUS",
    "psf_kernel",
    "psf_blur",
    "RayGrid",
    "make_ray_grid",
    "patch_for",
    "ring_for",
    "patch_shape",
    "ring_size",
    "moment_times",
    "sample_matrix",
    "substep_poses",
    "substeps_for",
    "intersect_plane",
    "pixel_coverage",
    "sharp_coverage",
    "mean_coverage",
    "sample_jacobian",
    "mean_coverage_jacobian",
    "coverage_samples",
    "sharp_image",
    "blurred_image",
    "render_smp",
    "pmp_coordinates",
    "pmp_image",
]
