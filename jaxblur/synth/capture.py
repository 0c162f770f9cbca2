"""Synthetic capture folders with their truth: `synthesize`."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import StereoRig
from ..io import write_capture, write_result
from .hifi import gray_levels, render_capture
from .placement import DrawShape, Place, random_paths
from .scene import IMAGE_SIZE, RADIUS_MM, SCENE_STREAM, canonical_rig, mid_exposure_px

__all__ = ["CAPTURE_FILES", "synthesize"]

# What `synthesize` writes into a capture folder.
CAPTURE_FILES = ("calibration.yaml", "left.png", "right.png", "capture.json", "truth.json")


# ------------------------------------------------------------------------------------ folders
def _check_destination(out: Path) -> None:
    """Refuse, before any work, a destination that is not a folder or not ours to replace."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    extra = sorted(p.name for p in out.iterdir() if p.name not in CAPTURE_FILES)
    if extra:
        raise ValueError(
            f"{out}: exists and holds files a synthetic capture does not write "
            f"({', '.join(extra[:3])}{', …' if len(extra) > 3 else ''}); choose another folder"
        )


def _place(tmp: Path, out: Path) -> None:
    """Move a finished capture folder `tmp` to `out`.

    A new `out` appears at once (one rename). An existing one is replaced file by file,
    each atomically, truth.json removed first and written last: a truth.json present always
    belongs to the images beside it. A folder with other files is refused, never emptied.
    """
    if not out.exists():
        os.rename(tmp, out)
        return
    _check_destination(out)  # again: it may have changed while we rendered
    (out / "truth.json").unlink(missing_ok=True)
    for name in CAPTURE_FILES:
        os.replace(tmp / name, out / name)
    tmp.rmdir()


def synthesize(
    out_folder: str | os.PathLike,
    *,
    seed: int,
    blur_px: float | Sequence[float],
    moments: int = 16,
    n_targets: int = 1,
    bits: int = 8,
    polarity: str = "bright",
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
    hints: bool = False,
    radius_mm: float = RADIUS_MM,
    background: float = 20.0,
    contrast: float = 180.0,
    rig: StereoRig | None = None,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
    draw_shape: DrawShape | None = None,
    place: Place | None = None,
    pair_mm: float | None = None,
    saturation: bool | None = None,
) -> dict:
    """Write a canonical synthetic capture folder with its truth; return the truth dict.

    The folder holds calibration.yaml, left.png, right.png and capture.json (the input
    contract of docs/formats.md, written by `io.write_capture`), with per-target hints
    {"left_px", "right_px"} (the dot centre's image at mid-exposure) only if `hints`, and
    truth.json::

        {"moments": N, "seed": S, "noise_sigma": σ (file gray levels), "bits": 8, ...,
         "targets": [{"id": k, "blur_px": b, "left_px": [u, v], "right_px": [u, v],
                      "moments": [{"t": t_i, "D_mm": [x, y, z], "r_rad": [rx, ry, rz]}, ...],
                      "path": {helix parameters of `HelicalPath`}}, ...]}

    The rig is `canonical_rig(seed)` (intrinsics jittered by ±1 %) unless given. Off the
    canonical scenario: `psf_sigma_px` blurs the dots by the optics (`render_clean`);
    `draw_shape` replaces the canonical helical arcs by another family's shapes
    (`random_path`, `jaxblur.synth.families`, whose "path" in truth.json has a "family"
    key); `place` puts the dots elsewhere in view (`place_off_centre`; with `wide_rig`
    where its distortion matters).

    `bits` is 8 (uint8 files), 16 or 12 (uint16 files; 12: levels 0–4095, clipped there as
    a 12-bit sensor clips: with `contrast` ≥ 255 − `background` the dot's core saturates,
    the levels being in 8-bit units). `saturation`:
    whether capture.json gives ``"saturation": 2^bits − 1``, the level where the data clip;
    by default (None) for 12 bits only, where the files' own maximum (65535) is not it.
    truth.json then has "saturation" too. "dot" in truth.json is the level before clipping.

    `pair_mm`: each of the `n_targets` dots gets a twin on the same part, `pair_mm` apart
    in the dots' plane (`random_pair`: the same motion and attitude, a random direction,
    the two streaks touching or overlapping in at least one image). Both are listed in
    truth.json's "targets", each with its own per-moment poses and with "part" (the pair's
    index, the ids 2k and 2k + 1); truth.json has "pair_mm".

    The folder is built in a temporary sibling and moved into place (see `_place`), so no
    reader ever sees a half-written capture or a truth.json that belongs to other images.
    """
    from .. import __version__

    if moments < 1 or n_targets < 1:
        raise ValueError(f"`moments={moments}` and `n_targets={n_targets}` must be ≥ 1")
    out = Path(out_folder)
    _check_destination(out)
    rig = canonical_rig(seed) if rig is None else rig
    if rig.image_size is None:
        rig = StereoRig(rig.left, rig.right, IMAGE_SIZE)
    if saturation is None:
        saturation = bits == 12
    gray_levels(bits, polarity, background, contrast)  # refuse bad levels before any work
    rng = np.random.default_rng([SCENE_STREAM, int(seed)])
    truths = random_paths(
        rng,
        moments,
        blur_px,
        rig,
        n_targets=n_targets,
        radius_mm=radius_mm,
        draw_shape=draw_shape,
        place=place,
        pair_mm=pair_mm,
    )
    left, right = render_capture(
        rig,
        truths,
        seed=seed,
        radius_mm=radius_mm,
        bits=bits,
        polarity=polarity,
        background=background,
        contrast=contrast,
        noise_sigma=noise_sigma,
        shot_noise=shot_noise,
        gain=gain,
        time_samples=time_samples,
        supersample=supersample,
        psf_sigma_px=psf_sigma_px,
    )
    bg, con, scale = gray_levels(bits, polarity, background, contrast)

    targets = []
    for k, tr in enumerate(truths):
        t_i, r_i, D_i = np.asarray(tr.t), np.asarray(tr.r), np.asarray(tr.D)
        targets.append(
            {
                "id": k,
                "blur_px": tr.blur_px,
                "left_px": mid_exposure_px(rig.left, tr.path),
                "right_px": mid_exposure_px(rig.right, tr.path),
                "moments": [
                    {"t": float(t), "D_mm": D.tolist(), "r_rad": r.tolist()}
                    for t, r, D in zip(t_i, r_i, D_i, strict=True)
                ],
                "path": tr.path.to_dict(),
            }
        )
        if pair_mm is not None:
            targets[-1]["part"] = k // 2
    capture = {
        "target": {"kind": "dot", "radius_mm": float(radius_mm), "polarity": polarity},
        "moments": int(moments),
    }
    top = 2**bits - 1
    if saturation:
        capture["saturation"] = top
    if hints:
        capture["targets"] = [
            {
                "left_px": [round(x, 3) for x in t["left_px"]],
                "right_px": [round(x, 3) for x in t["right_px"]],
            }
            for t in targets
        ]
    truth = {
        "jaxblur_version": __version__,
        "seed": int(seed),
        "moments": int(moments),
        "noise_sigma": float(noise_sigma * scale),
        "shot_noise": bool(shot_noise),
        "gain": float(gain * scale) if shot_noise else None,
        "bits": int(bits),
        "polarity": polarity,
        "radius_mm": float(radius_mm),
        "background": float(bg),
        "dot": float(bg + con),
        "time_samples": int(time_samples),
        "supersample": int(supersample),
        "psf_sigma_px": float(psf_sigma_px),
        "targets": targets,
    }
    if saturation:
        truth["saturation"] = top
    if pair_mm is not None:
        truth["pair_mm"] = float(pair_mm)

    out.parent.mkdir(parents=True, exist_ok=True)
    # A sibling (same filesystem, so the final rename is atomic); os.mkdir, not mkdtemp,
    # so that the folder gets the user's usual permissions rather than 0700.
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    os.mkdir(tmp)
    try:
        write_capture(tmp, rig, left, right, capture)
        write_result(tmp / "truth.json", truth)
        _place(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return truth
