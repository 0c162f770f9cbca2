"""From detections to `FitProblem`s: the one place that picks a fit's static sizes.

A capture's dots are fitted on crops of one common size, with one sub-step count, one
evaluation patch and one Jacobian ring (`ProblemSizes`): those sizes key the compilation of
the fit, so that one compilation serves every dot of a capture. `prepare_capture` detects
and matches the dots, triangulates their straight starts and builds their problems;
`prepare_problem` builds one problem from images, crop boxes and a start; `monocular` and
`view_start` give the one-view problems and starts that `jaxblur.search` races.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from ._exported import persistent_jit
from .camera import StereoRig
from .detect import Crop, DetectionError, Target, find_targets, initial_path
from .fit import FitConfig, FitProblem, coverage, layout_pins, psf_pins
from .io import Capture
from .path import make_path_model
from .render import DotTarget, make_ray_grid, patch_for, ring_for, substeps_for
from .render.rays import project_points

__all__ = [
    "Box",
    "ProblemSizes",
    "crop_size",
    "PreparedCapture",
    "estimate_noise",
    "moment_step_px",
    "problem_sizes",
    "prepare_problem",
    "prepare_capture",
    "monocular",
    "view_start",
    "Shapes",
]

Box = tuple[int, int, int, int]  # a crop of an image: (u0, v0, width, height), pixels

# The evaluation patch holds the dot's image plus this margin (px) for the fit's moves.
PATCH_MARGIN_PX = 6.0
# Patch sides are rounded up to this multiple: the patch keys the fit's compilation, and
# canonical dots need 40 or 44 px from capture to capture. Pixels beyond the dot's image
# add zeros: the same fit to the bit, in the same time (docs/results.md).
PATCH_MULTIPLE = 16
# Crops whose sides differ by at most this ratio are fitted square: the crop keys the fit's
# compilation, and a streak's direction turns its crop from 64 × 48 in one capture to
# 48 × 64 in the next. Square costs up to this ratio in pixels (docs/results.md).
SQUARE_CROP_RATIO = 1.5
# At least this many exposure sub-samples a moment: short streaks need 1 or 2 from capture to
# capture (`render.substeps_for`), each a compilation of its own; 2 serves both.
MIN_SUBSTEPS = 2


@dataclass(frozen=True)
class ProblemSizes:
    """The static sizes of a fit (they key its compilation).

    substeps: exposure sub-samples per moment (`render.substeps_for`); patch: the side (px)
    of the window each sub-sample is evaluated in (`render.RayGrid.patch`); ring: the
    pixels per sub-sample its pose Jacobian is evaluated at (`render.RayGrid.ring`)."""

    substeps: int
    patch: int
    ring: int


@dataclass(frozen=True)
class Shapes:
    """The shapes that key a fit's compilation: the crop size (w, h) in px and the
    `ProblemSizes`. A capture's dots share one; a sequence passes the union of its frames'
    (`prepare_capture(shapes=)`) so that every frame reuses one compiled fit."""

    crop: tuple[int, int]
    sizes: ProblemSizes

    def union(self, other: Shapes | None) -> Shapes:
        """The elementwise larger of two (each serves what either served)."""
        if other is None:
            return self
        a, b = self.sizes, other.sizes
        return Shapes(
            (max(self.crop[0], other.crop[0]), max(self.crop[1], other.crop[1])),
            ProblemSizes(max(a.substeps, b.substeps), max(a.patch, b.patch), max(a.ring, b.ring)),
        )


def moment_step_px(rig: StereoRig, D: np.ndarray) -> float:
    """The largest image motion (px) between consecutive moments of a path, in either camera
    (what `render.substeps_for` needs to choose the exposure sub-samples)."""
    step = 0.0
    for cam in rig.cameras:
        uv = project_points(cam, D)
        step = max(step, float(np.max(np.linalg.norm(np.diff(uv, axis=0), axis=-1), initial=0.0)))
    return step


def problem_sizes(
    rig: StereoRig,
    target: DotTarget,
    paths: Sequence[Float[np.ndarray, "N 3"]],
    config: FitConfig = FitConfig(),
) -> ProblemSizes:
    """The sizes that serve every one of `paths` (the dots' starts) in both cameras: enough
    sub-samples that each moves ≤ 0.5 px between them, and at least `MIN_SUBSTEPS` (unless
    `config.substeps` says), a patch and a ring that hold each dot's image."""
    step = max(moment_step_px(rig, D) for D in paths)
    substeps = config.substeps or max(MIN_SUBSTEPS, substeps_for(step))
    patch = max(
        patch_for(cam, target, D, margin_px=PATCH_MARGIN_PX, multiple=PATCH_MULTIPLE)
        for D in paths
        for cam in rig.cameras
    )
    ring = max(ring_for(cam, target, D) for D in paths for cam in rig.cameras)
    return ProblemSizes(int(substeps), int(patch), int(ring))


def estimate_noise(crop: np.ndarray, border: int = 3) -> tuple[float, float]:
    """(background level, read-noise σ) from the crop's outer ring of `border` pixels.

    A clipped standard deviation rather than the MAD: on 8-bit data with σ ≈ 2 the MAD of
    integer gray levels is itself quantised (1.48 or 2.97), the clipped SD is not.
    """
    a = np.asarray(crop, dtype=float)
    ring = np.concatenate(
        [
            a[:border].ravel(),
            a[-border:].ravel(),
            a[border:-border, :border].ravel(),
            a[border:-border, -border:].ravel(),
        ]
    )
    mu, sd = float(np.median(ring)), float(np.std(ring))
    for _ in range(5):
        keep = np.abs(ring - mu) <= 3.5 * max(sd, 1e-3)
        mu, sd = float(np.mean(ring[keep])), float(np.std(ring[keep]))
    return mu, max(sd, 0.5)


def _box3(a: np.ndarray) -> np.ndarray:
    """The 3 × 3 mean of each pixel (edges repeated)."""
    p = np.pad(a, 1, mode="edge")
    h, w = a.shape
    return sum(p[i : i + h, j : j + w] for i in range(3) for j in range(3)) / 9.0


def prepare_problem(
    rig: StereoRig,
    images: tuple[np.ndarray, np.ndarray],
    boxes: tuple[Box, Box],
    target: DotTarget,
    r0: Float[np.ndarray, "N 3"],
    D0: Float[np.ndarray, "N 3"],
    config: FitConfig = FitConfig(),
    *,
    sizes: ProblemSizes | None = None,
    levels: tuple[float, float] | None = (0.0, 255.0),
    gain: float | None = None,
    psf_search: bool = False,
) -> FitProblem:
    """A `FitProblem` from full images, each camera's crop box and an initial path (r0, D0).

    `sizes`: the static sizes (`ProblemSizes`); None: `problem_sizes` of this one start.
    Problems that are to be batched, or to share one compilation, need the same sizes.
    `psf_search` frees each camera's PSF variance for the whole fit (except its
    `monocular` starts) instead of for the kept fit alone (`FitConfig.psf`; the pins are
    data: no new compilation).

    Each pixel is weighted by 1/σ, σ the noise of the crop's background
    (`estimate_noise`). With the camera's `gain` (gray levels of the file per electron,
    > 0), by the shot noise as well: σ² = σ_bg² + gain · (I − b), I the observed level
    smoothed 3 × 3 (a weight that followed the pixel's own noise would bias the fit), b
    the background, σ² at least σ_bg²/4 (a dark dot). Pixels clipped at either end of
    the sensor's range (≤ levels[0] or ≥ levels[1]) get zero weight: a clipped value is
    not Gaussian about the model, and keeping it would bias the fit.
    """
    if gain is not None and not gain >= 0.0:
        raise ValueError(f"`gain={gain!r}` must be ≥ 0 (gray levels per electron)")
    r0 = np.asarray(r0, dtype=float)
    D0 = np.asarray(D0, dtype=float)
    n = r0.shape[0]
    if r0.shape != (n, 3) or D0.shape != (n, 3):
        raise ValueError(f"initial path `r0` {r0.shape} and `D0` {D0.shape} must both be (N, 3)")
    sizes = problem_sizes(rig, target, [D0], config) if sizes is None else sizes
    grids, obs, wts, sig, phot = [], [], [], [], []
    for cam, img, (u0, v0, w, h) in zip(rig.cameras, images, boxes, strict=True):
        img = np.asarray(img, dtype=float)
        sub = img[v0 : v0 + h, u0 : u0 + w]
        if sub.shape != (h, w):
            raise ValueError(f"crop box {(u0, v0, w, h)} does not lie inside the image {img.shape}")
        # Each sub-sample is evaluated only in a patch around the dot's projected centre
        # (exact while the patch holds the dot): a 64×64 crop holds a ~25 px dot.
        patch = sizes.patch if sizes.patch < min(w, h) else None
        grid = make_ray_grid(cam, u0, v0, w, h, patch=patch, ring=sizes.ring)
        b0, s0 = estimate_noise(sub)
        if gain:
            var = s0**2 + gain * (_box3(sub) - b0)
            wt = 1.0 / np.sqrt(np.maximum(var, 0.25 * s0**2))
        else:
            wt = np.full(sub.shape, 1.0 / s0)
        if levels is not None:
            wt[(sub <= levels[0]) | (sub >= levels[1])] = 0.0
        wt[~np.asarray(jnp.all(grid.ok, axis=-1))] = 0.0
        grids.append(grid)
        obs.append(jnp.asarray(sub))
        wts.append(jnp.asarray(wt))
        sig.append(s0)
        phot.append(b0)
    path = make_path_model(
        config.path,
        n,
        degree=config.max_degree,
        tilt_degree=config.tilt_degree,
        knots=config.knots,
        rz=r0[:, 2],
        substeps=sizes.substeps,
    )
    cD0, cr0 = path.fit_coefficients(jnp.asarray(r0), jnp.asarray(D0))
    r_init, D_init = path.poses(cD0, cr0)
    r_sub, D_sub = path.sub_poses(cD0, cr0)
    # Contrast from the flux: Σ(I − b) = a · Σ coverage at the initial path.
    phot0 = []
    for grid, o, b0 in zip(grids, obs, phot, strict=True):
        flux = float(jnp.sum(o - b0))
        area = float(jnp.sum(coverage(grid, target, r_sub, D_sub)))
        sign = 1.0 if target.polarity == "bright" else -1.0
        a0 = flux / area if area > 1.0 else sign * 100.0
        if np.sign(a0) != sign:
            a0 = sign * abs(a0)
        phot0.append([b0, a0, 0.0])  # the PSF from a sharp lens
    # Position scale: one pixel at the dot's depth in the left camera.
    z = float(np.mean(np.asarray(rig.left.depth(jnp.asarray(D0)))))
    scale_D = z / float(rig.left.fx)
    return FitProblem(
        crops=tuple(grids),
        observed=tuple(obs),
        weight=tuple(wts),
        sigma=jnp.asarray(sig),
        target=target,
        path=path,
        cD0=cD0,
        cr0=cr0,
        phot0=jnp.asarray(phot0),
        # The scalars get an explicit dtype: `jnp.asarray` of a Python float is weakly
        # typed, and a weak leaf where another problem of the same shapes has a strong one
        # (`monocular`'s depth_ref) keys a second compilation of the whole fit.
        scale_D=jnp.asarray(scale_D, float),
        r0=jnp.asarray(r_init),
        D0=jnp.asarray(D_init),
        smooth_weight=jnp.asarray(
            1.0 / config.smoothness_mm if config.path == "free" else 0.0, float
        ),
        pin=psf_pins(
            layout_pins(path, cD0.shape[0], cr0.shape[0]),
            free=psf_search and config.psf != "none",
        ),
        depth_axis=jnp.asarray(rig.left.R)[2],
        depth_origin=jnp.asarray(rig.left.center),
        depth_ref=jnp.asarray(z, float),
        depth_weight=jnp.asarray(0.0, float),
    )


def monocular(
    problem: FitProblem, camera: int, rig: StereoRig, depth_sd_mm: float = 1.0
) -> FitProblem:
    """The problem restricted to one camera's crop (the other's pixels weighted 0).

    One view fixes the dot's image path but hardly its depth (only through the dot's
    size, ~0.01 px per mm at 1 m), so a soft prior holds every moment's depth along that
    camera's axis near the start's mean depth (sd `depth_sd_mm`); without it LM wanders
    along the null direction for hundreds of steps. Same shapes as the stereo problem: the
    same compiled fit serves both. `jaxblur.search` starts the stereo fit from each view's
    own path (robust against the wrong left ↔ right pairing of moments that a straight
    start falls into on folded or short streaks).
    """
    if camera not in (0, 1):
        raise ValueError(f"`camera={camera!r}` must be 0 (left) or 1 (right)")
    cam = rig.cameras[camera]
    axis = jnp.asarray(cam.R)[2]  # the optical axis in the world frame
    origin = jnp.asarray(cam.center)
    weight = tuple(w if c == camera else jnp.zeros_like(w) for c, w in enumerate(problem.weight))
    return dataclasses.replace(
        problem,
        weight=weight,
        depth_axis=axis,
        depth_origin=origin,
        depth_ref=jnp.mean((problem.D0 - origin) @ axis),
        depth_weight=jnp.asarray(1.0 / depth_sd_mm, float),
        # One view's PSF trades off against its path's length (a short streak or a
        # blurred blob): held sharp, the start is the path's shape alone.
        pin=psf_pins(problem.pin, free=False),
    )


@persistent_jit
def _view_points(rig, camera, left_px, right_px, D):
    # Jitted: run eagerly, the triangulation and the iterative undistortion compiled their
    # loops anew on every call. `camera` (0 or 1) is an array, so that one compilation
    # serves both views (the cameras' fields are all arrays of the same shapes).
    cam = jax.tree.map(lambda a, b: jnp.where(camera == 0, a, b), *rig.cameras)
    z = cam.depth(rig.triangulate(left_px, right_px))
    _, dirs, _ = cam.pixel_rays(cam.project(D))
    # Rays from the camera centre, scaled to camera-frame depth z (their z component is 1).
    return cam.center + z * dirs


def view_start(rig: StereoRig, target: Target, D: np.ndarray, camera: int) -> np.ndarray:
    """A start from one view: the image of path D in `camera`, put at one depth (that of
    the triangulated blob centres, along that camera's axis).

    On short or folded streaks the stereo start is unreliable in depth: a tilted dot's
    ellipse reads as a few pixels of motion with different axes in the two views, so the
    two "ends" triangulate at different depths, and the images hardly constrain that depth
    trend afterwards. A start that keeps one view's image path and no depth trend leaves
    the fit only the depth to find.
    """
    return np.asarray(
        _view_points(
            rig,
            jnp.asarray(camera),
            jnp.asarray(target.left.centroid),
            jnp.asarray(target.right.centroid),
            jnp.asarray(D),
        )
    )


def _centred_box(crop: Crop, size: tuple[int, int], shape: tuple[int, int]) -> Box:
    """A box of the common `size` (w, h) centred on a detector crop, inside the image."""
    w, h = size
    H, W = shape
    cu = crop.u0 + crop.width / 2.0
    cv = crop.v0 + crop.height / 2.0
    u0 = int(np.clip(round(cu - w / 2.0), 0, max(W - w, 0)))
    v0 = int(np.clip(round(cv - h / 2.0), 0, max(H - h, 0)))
    return u0, v0, min(w, W), min(h, H)


def _round_up(x: float, m: int = 16) -> int:
    return int(m * np.ceil(x / m))


def crop_size(widths: Sequence[int], heights: Sequence[int]) -> tuple[int, int]:
    """The common crop (w, h) of crops of these sizes: each side the largest, rounded up to
    16 px, and square where the sides differ by at most `SQUARE_CROP_RATIO` (one
    compilation whichever way the streaks run)."""
    w, h = _round_up(max(widths)), _round_up(max(heights))
    if max(w, h) <= SQUARE_CROP_RATIO * min(w, h):
        w = h = max(w, h)
    return w, h


@dataclass
class PreparedCapture:
    """A capture's dots ready to fit: detections, crop boxes and `FitProblem`s.

    All problems share one crop size and one `ProblemSizes`, so they share one compiled
    fit and can be stacked for a batch. `problems` start from the streak-end path,
    `alternative(k)` from its constant-depth variant (`view_start`); `problem_for` builds a
    dot's problem from any other start on the same crops, and `rebuilt` the same problems
    with another noise model or PSF search (`inits`: each dot's streak-end path).
    """

    capture: Capture
    config: FitConfig
    targets: list[Target]
    ids: list  # each dot's id in the results (a hint's "id", or the detection order)
    boxes: list[tuple[Box, Box]]
    inits: list[tuple[np.ndarray, np.ndarray]]
    skipped: list[dict]
    sizes: ProblemSizes | None = None
    gain: float | None = None
    psf_search: bool = False
    problems: list[FitProblem] = dataclasses.field(default_factory=list)
    _alternatives: dict[int, FitProblem] = dataclasses.field(default_factory=dict, repr=False)

    @property
    def shapes(self) -> Shapes | None:
        """The crop size and sizes every problem of this capture has (None without dots)."""
        if self.sizes is None or not self.boxes:
            return None
        w, h = self.boxes[0][0][2:4]
        return Shapes((int(w), int(h)), self.sizes)

    def rebuilt(self, **changes) -> PreparedCapture:
        """The same dots, detections and starts, their problems built again with
        `changes` to `gain` and `psf_search` (`prepare_problem`)."""
        prep = dataclasses.replace(self, **changes, problems=[], _alternatives={})
        for k, (r0, D0) in enumerate(prep.inits):
            prep.problems.append(prep.problem_for(k, r0, D0))
        return prep

    def alternative(self, k: int) -> FitProblem:
        """Dot k's problem from the constant-depth variant of its streak-end path
        (`view_start`), built when first asked for: most dots never race from it."""
        if k not in self._alternatives:
            r0, D0 = self.inits[k]
            D = view_start(self.capture.rig, self.targets[k], D0, 0)
            self._alternatives.setdefault(k, self.problem_for(k, r0, D))
        return self._alternatives[k]

    def problem_for(self, k: int, r0: np.ndarray, D0: np.ndarray) -> FitProblem:
        """Dot k's problem (same crops and sizes) from the start (r0, D0)."""
        cap = self.capture
        return prepare_problem(
            cap.rig,
            (cap.left, cap.right),
            self.boxes[k],
            DotTarget(cap.radius_mm, cap.polarity),
            np.asarray(r0),
            np.asarray(D0),
            self.config,
            sizes=self.sizes,
            levels=(0.0, float(cap.saturation)),
            gain=self.gain,
            psf_search=self.psf_search,
        )


def prepare_capture(
    capture: Capture,
    config: FitConfig | None = None,
    *,
    moments: int | None = None,
    gain: float | None = None,
    shapes: Shapes | None = None,
    build: bool = True,
) -> PreparedCapture:
    """Detect and match every dot, triangulate initial paths, and build their problems.

    Dots whose streak touches the image border are skipped with a warning (a cut streak
    would bias the fit) and listed in `skipped`, as are dots without a straight start
    (their blob centres triangulate behind a camera, or their streak's ends cannot be
    undistorted); saturated pixels get zero weight. `moments`: N (default: the
    capture's). `gain` (gray levels per electron): weight the pixels by shot noise too
    (`prepare_problem`). `shapes`: at least this crop size and these sizes (a sequence's,
    so that its frames share one compiled fit; `PreparedCapture.shapes` is what was used).
    `build` False: detections, starts and shapes only, no problems (to probe a frame's
    shapes).
    """
    config = FitConfig() if config is None else config
    n = int(moments or capture.moments)
    search = find_targets(
        capture.rig,
        capture.left,
        capture.right,
        capture.radius_mm,
        capture.polarity,
        hints=capture.hints,
        bit_depth=capture.bit_depth,
        saturation=capture.saturation,
        names=(str(capture.image_paths[0]), str(capture.image_paths[1])),
    )

    def dot_id(tg: Target):
        # A hint's id where capture.json names one; else the detection order (`Target.id`).
        return tg.id if tg.hint is None or capture.hint_ids is None else capture.hint_ids[tg.hint]

    skipped = []
    for sk in search.skipped:
        entry = {"reason": sk.reason, "hint": None if sk.hint is None else int(sk.hint)}
        if sk.hint is not None and capture.hint_ids is not None:
            entry["id"] = capture.hint_ids[sk.hint]
        skipped.append(entry)
    inside = []
    for tg in search.targets:
        if "touches_border" in tg.flags:
            where = np.round(tg.left.centroid, 1).tolist()
            warnings.warn(f"target at left {where} touches the image border: skipped", stacklevel=2)
            skipped.append(
                {
                    "id": dot_id(tg),
                    "reason": "touches_border",
                    "left_px": np.asarray(tg.left.centroid).tolist(),
                }
            )
        else:
            inside.append(tg)
    usable, inits = [], []
    for tg in inside:
        where = np.round(tg.left.centroid, 1).tolist()
        try:
            inits.append(initial_path(capture.rig, tg.left, tg.right, n))
        except DetectionError as err:
            warnings.warn(f"target at left {where}: no initial path ({err}): skipped", stacklevel=2)
            skipped.append(
                {
                    "id": dot_id(tg),
                    "reason": "no_initial_path",
                    "left_px": where,
                    "detail": str(err),
                }
            )
            continue
        usable.append(tg)
    prep = PreparedCapture(capture, config, usable, [dot_id(t) for t in usable], [], inits, skipped)
    if not usable:
        return prep
    # One crop size and one set of static sizes for all dots: one compilation per capture.
    w, h = crop_size(
        [c.width for t in usable for c in (t.crop_left, t.crop_right)],
        [c.height for t in usable for c in (t.crop_left, t.crop_right)],
    )
    target = DotTarget(capture.radius_mm, capture.polarity)
    own = Shapes((w, h), problem_sizes(capture.rig, target, [D0 for _r0, D0 in inits], config))
    used = own.union(shapes)
    # A crop no larger than the image (a sequence's union may exceed a small frame).
    H, W = capture.left.shape
    used = dataclasses.replace(used, crop=(min(used.crop[0], W), min(used.crop[1], H)))
    prep.boxes = [
        (
            _centred_box(tg.crop_left, used.crop, (H, W)),
            _centred_box(tg.crop_right, used.crop, (H, W)),
        )
        for tg in usable
    ]
    prep.sizes = used.sizes
    return prep.rebuilt(gain=gain) if build else prep
