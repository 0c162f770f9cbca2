"""Synthetic captures with known truth: the canonical scenario (docs/results.md).

A scene is a calibrated stereo rig and one or more dots, each moving along a helical arc
(with a drift in depth and a slow tilt of its normal) during the exposure. The images are
rendered with much higher fidelity than the fit's model, so that a test never fits the
renderer to its own output:

| | fit's model (`render.render_smp`) | synth |
| --- | --- | --- |
| edges | exact box coverage of a straight edge | hard edge, point samples |
| samples per pixel | 1 | 64 (8 × 8) |
| exposure | N moments × few substeps, piecewise linear | 256 times on the continuous path |

then Gaussian read noise (optionally shot noise) and quantisation to 8 or 16 bits.

`synthesize` writes a capture folder (the input contract, through `jaxblur.io`) with a
`truth.json` beside the images; `jaxblur synth` is its command line.

The package's files: `scene` (the rig, the helical paths, their images), `placement` (random
paths placed in view and scaled to a blur), `hifi` (the renderer, gray levels and noise),
`capture` (`synthesize`: folders with truth). Every public name is importable from
`jaxblur.synth`.
"""

from .capture import CAPTURE_FILES, synthesize
from .hifi import add_noise, crop_box, gray_levels, render_capture, render_clean, render_path_crop
from .placement import random_path, random_paths
from .scene import (
    BASELINE_MM,
    DEPTH_MM,
    IMAGE_SIZE,
    RADIUS_MM,
    VERGENCE_RAD,
    HelicalPath,
    PathTruth,
    canonical_rig,
    image_extent,
    mid_exposure_px,
    path_bbox,
)

__all__ = [
    "HelicalPath",
    "PathTruth",
    "canonical_rig",
    "random_path",
    "random_paths",
    "path_bbox",
    "crop_box",
    "image_extent",
    "mid_exposure_px",
    "render_path_crop",
    "render_clean",
    "add_noise",
    "render_capture",
    "synthesize",
    "gray_levels",
    "CAPTURE_FILES",
    "IMAGE_SIZE",
    "BASELINE_MM",
    "VERGENCE_RAD",
    "DEPTH_MM",
    "RADIUS_MM",
]
