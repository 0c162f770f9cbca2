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

then Gaussian read noise (optionally shot noise) and quantisation to 8, 12 or 16 bits.

`synthesize` writes a capture folder (the input contract, through `jaxblur.io`) with a
`truth.json` beside the images; `jaxblur synth` is its command line.

Off the canonical scenario (to score the fit on captures it was not tuned on): other path
families (`families`: oblique dots, accelerating lines, Bézier curves with a turning normal,
motion along the line of sight, tumbling arcs), a wide distorting lens (`wide_rig`) with the
dots placed off the image centre (`place_off_centre`), 12-bit data with a saturated core
(`synthesize(bits=12)`), and touching pairs of dots on one part (`synthesize(pair_mm=)`).

Sequences (`sequence`): several markers on one moving part over many frames of a stereo
high-speed video, for the fit of sequences. The part is a disc spinning about its tilted
normal (`RotatingDisc`) or a cantilever vibrating in its first bending mode with a twist
(`VibratingBeam`): a continuous pose of time in seconds with its analytic velocity.
`synthesize_sequence` renders each frame's exposure window of it with the same renderer
(one crop per marker, frame and camera) and writes cam0/frame_%06d.png,
cam1/frame_%06d.png, a capture.json with a "sequence" entry, truth.json (every frame's
per-moment poses, times and velocities) and truth_trajectories.csv (docs/formats.md,
"Synthetic sequences"); `jaxblur synth --frames` is its command line. Rendering dominates:
40 frames of 3 markers take ≈ 30–40 s on 2 CPU cores at the default fidelity.

The package's files: `scene` (the rigs, the helical paths, their images), `families` (the
other path families), `placement` (random paths placed in view and scaled to a blur, touching
pairs), `hifi` (the renderer, gray levels and noise), `capture` (`synthesize`: folders with
truth), `sequence` (the moving parts, `synthesize_sequence`). Every public name is
importable from `jaxblur.synth`.
"""

from .capture import CAPTURE_FILES, synthesize
from .families import (
    RIG_EYE_MM,
    SIGHTLINE_LATERAL,
    AcceleratingLine,
    BezierPath,
    ObliquePath,
    OffPath,
    RigidOffset,
    SightlinePath,
    draw_accelerating_line,
    draw_bezier,
    draw_oblique,
    draw_off_path,
    draw_sightline,
)
from .hifi import add_noise, crop_box, gray_levels, render_capture, render_clean, render_path_crop
from .placement import (
    place_canonical,
    place_off_centre,
    random_pair,
    random_path,
    random_paths,
    streak_gap_px,
)
from .scene import (
    BASELINE_MM,
    DEPTH_MM,
    IMAGE_SIZE,
    RADIUS_MM,
    VERGENCE_RAD,
    WIDE_DIST,
    WIDE_FOCAL_PX,
    HelicalPath,
    PathTruth,
    canonical_rig,
    draw_helical,
    image_extent,
    mid_exposure_px,
    path_bbox,
    wide_rig,
)
from .sequence import (
    MOTIONS,
    SEQUENCE_FILES,
    TRUTH_TRAJECTORY_COLUMNS,
    ExposurePath,
    RotatingDisc,
    VibratingBeam,
    draw_beam,
    draw_disc,
    exposure_paths,
    mode_shape,
    motion_from_truth,
    sequence_motion,
    synthesize_sequence,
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
    "wide_rig",
    "WIDE_FOCAL_PX",
    "WIDE_DIST",
    "draw_helical",
    "place_canonical",
    "place_off_centre",
    "random_pair",
    "streak_gap_px",
    "OffPath",
    "draw_off_path",
    "ObliquePath",
    "draw_oblique",
    "AcceleratingLine",
    "draw_accelerating_line",
    "BezierPath",
    "draw_bezier",
    "SightlinePath",
    "draw_sightline",
    "RigidOffset",
    "RIG_EYE_MM",
    "SIGHTLINE_LATERAL",
    "RotatingDisc",
    "VibratingBeam",
    "ExposurePath",
    "draw_disc",
    "draw_beam",
    "mode_shape",
    "exposure_paths",
    "sequence_motion",
    "motion_from_truth",
    "synthesize_sequence",
    "MOTIONS",
    "SEQUENCE_FILES",
    "TRUTH_TRAJECTORY_COLUMNS",
]
