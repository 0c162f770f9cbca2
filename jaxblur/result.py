"""The output contract: one fitted dot (`FittedTarget`) and the result.json of a capture.

docs/formats.md describes every field of result.json and jaxblur/schemas/result.schema.json
is its JSON Schema (`jaxblur.formats`); `result_dict` writes them, and `csv_rows` turns a
result into the tidy table of `jaxblur export` (one row a dot and moment).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from . import __version__
from .detect import Target
from .fit import FitConfig, FitResult
from .formats import CSV_COLUMNS, SCHEMA_VERSION
from .io import Capture
from .prepare import Box
from .render import moment_times
from .search import Rival

__all__ = [
    "SCHEMA_VERSION",
    "CONVENTIONS",
    "CSV_COLUMNS",
    "FittedTarget",
    "model_name",
    "target_dict",
    "result_dict",
    "settings_dict",
    "rig_hash",
    "csv_rows",
]

# What the numbers of result.json mean (docs/formats.md, "Conventions").
CONVENTIONS = {
    "units": {"length": "mm", "angle": "rad", "image": "px", "time": "fraction of the exposure"},
    "world_frame": "the left camera's frame, OpenCV axes (x right, y down, z forward)",
    "stereo": "X_right = R · X_left + T (cv2.stereoCalibrate)",
    "pixels": "(u, v) = (column, row), integer coordinates at pixel centres",
    "pose": "X_world = R(r) · X_target + D, the dot in its plane Z = 0, normal +Z",
    "rotation": "R(r) = Rz(rz) · Ry(ry) · Rx(rx), r = (rx, ry, rz)",
    "moments": "t_i = (i − ½)/N, i = 1..N",
    "direction": "a single blurred pair does not show which way the dot moved: the "
    "moments may be reversed against the truth",
}


@dataclass
class FittedTarget:
    """One dot's detection, crop boxes and fit.

    id: the dot's id: its hint's "id" in capture.json, or (without hints) its place in
    the detection order, by decreasing brightness of its left blob, counted before any
    dot is skipped (so it does not change when another dot is); boxes: each camera's crop (u0, v0,
    width, height); seconds: the wall time of its fits; model: the path model kept
    (`model_name`); gain: the shot-noise gain its pixels were weighted with, if any."""

    id: int | str | float
    target: Target
    boxes: tuple[Box, Box]
    result: FitResult
    seconds: float
    model: str = ""
    gain: float | None = None
    # The verdict of `pipeline.fit_capture`: "good", "suspect" or "failed", and its
    # warnings ({"code", "message"}); "unjudged" for a fit that was not judged.
    quality: str = "unjudged"
    warnings: list[dict] = dataclasses.field(default_factory=list)
    # The best fit from the other starts where the search made one (`search.Rival`).
    rival: Rival | None = None
    # How far (mm, `metrics.path_error`) the path moved when the capture was fitted again
    # with the auto gain (`pipeline.Settings.gain`), from its fit at the background's σ;
    # None where it was not.
    gain_shift_mm: float | None = None


def model_name(config: FitConfig, result: FitResult) -> str:
    """The path model a fit kept: "arc", "poly<degree>" (e.g. "poly4"), "spline", "free"."""
    if config.path == "arc" or (config.path == "poly" and int(result.degree) == -1):
        return "arc"
    return f"poly{int(result.degree)}" if config.path == "poly" else config.path


def _moments(t, r, D, D_sd=None, D_cov=None, V=None, V_sd=None) -> list[dict]:
    # Host arrays first: indexing a device array is an operation of its own, moment by moment.
    r, D, D_sd, D_cov, V, V_sd = (
        None if v is None else np.asarray(v) for v in (r, D, D_sd, D_cov, V, V_sd)
    )
    out = []
    for i in range(len(t)):
        m = {
            "t": float(t[i]),
            "D_mm": np.asarray(D[i]).tolist(),
            "r_rad": np.asarray(r[i]).tolist(),
        }
        for key, v in (
            ("D_sd_mm", D_sd),
            ("D_cov_mm2", D_cov),
            ("dD_dt_mm", V),
            ("dD_dt_sd_mm", V_sd),
        ):
            if v is not None:
                m[key] = np.asarray(v[i]).tolist()
        out.append(m)
    return out


def target_dict(f: FittedTarget) -> dict:
    """One entry of result.json's "targets" (world frame, mm, rad)."""
    res = f.result
    t = moment_times(res.D.shape[0])
    return {
        "id": f.id,
        "left_px": np.asarray(f.target.left.centroid).tolist(),
        "right_px": np.asarray(f.target.right.centroid).tolist(),
        "quality": f.quality,
        "warnings": list(f.warnings),
        "converged": bool(res.converged),
        "path_model": f.model,
        "steps": int(res.steps),
        "residual_rms": float(res.residual_rms),
        "noise_sigma": float(res.noise_sigma),
        "noise_gain": f.gain,
        # Each camera's fitted PSF variance (px², σ² of a Gaussian; 0: held sharp).
        "psf_var_px2": np.asarray(res.photometry)[:, 2].tolist(),
        "crlb_mm": float(res.crlb_mm),
        # Akaike's criterion of the fit kept (χ² + 2 × free parameters): lower is better,
        # between fits of the same crops and noise model.
        "aic": float(res.aic),
        "seconds": float(f.seconds),
        "flags": list(f.target.flags),
        "crops_px": [list(map(int, b)) for b in f.boxes],
        "moments": _moments(t, res.r, res.D, res.D_sd, res.D_cov, res.V, res.V_sd),
        "initial_moments": _moments(t, res.r0, res.D0),
    }


def settings_dict(settings: Any) -> Any:
    """The settings a result was fitted with (`pipeline.Settings`), as plain JSON:
    dataclasses and equinox modules by their fields, other objects (a lineax solver) by
    their repr."""
    if dataclasses.is_dataclass(settings) and not isinstance(settings, type):
        return {
            f.name: settings_dict(getattr(settings, f.name)) for f in dataclasses.fields(settings)
        }
    if isinstance(settings, (list, tuple)):
        return [settings_dict(v) for v in settings]
    if settings is None or isinstance(settings, (bool, int, float, str)):
        return settings
    return repr(settings)


def rig_hash(rig: Any) -> str:
    """sha256 of a calibration's numbers (every array of the `StereoRig`, float64)."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(rig):
        h.update(np.ascontiguousarray(np.asarray(leaf, dtype=np.float64)).tobytes())
    return h.hexdigest()


def result_dict(
    capture: Capture,
    fitted: list[FittedTarget],
    skipped: list[dict],
    settings: Any = None,
    *,
    complete: bool = True,
    sequence: dict | None = None,
) -> dict:
    """The result.json of a capture (docs/formats.md): the fitted dots, the skipped ones,
    and what is needed to read them (schema version, conventions, the `settings` used, the
    calibration's hash). `complete` False marks a result written before every dot was
    fitted (a run that failed late). `sequence`: a sequence frame's {"frame", "time_s",
    "frame_rate_hz", "exposure_s", "linked"} (docs/formats.md, "Sequences")."""
    out = {
        "schema_version": SCHEMA_VERSION,
        "jaxblur_version": __version__,
        "capture": str(capture.folder),
        "calibration_sha256": rig_hash(capture.rig),
        "complete": bool(complete),
        "conventions": CONVENTIONS,
        "settings": None if settings is None else settings_dict(settings),
        "moments": int(fitted[0].result.D.shape[0]) if fitted else int(capture.moments),
        "targets": [target_dict(f) for f in fitted],
        "skipped": skipped,
    }
    if sequence is not None:
        out["sequence"] = sequence
    return out


def csv_rows(result: dict) -> list[dict]:
    """The tidy table of a result.json (`CSV_COLUMNS`): one row a dot and moment."""
    rows = []
    for tg in result["targets"]:
        for k, m in enumerate(tg["moments"]):
            sd = m.get("D_sd_mm") or [None] * 3
            row = {"id": tg["id"], "moment": k + 1, "t": m["t"]}
            row.update(zip(("x_mm", "y_mm", "z_mm"), m["D_mm"], strict=True))
            row.update(zip(("sd_x_mm", "sd_y_mm", "sd_z_mm"), sd, strict=True))
            row.update(zip(("rx_rad", "ry_rad", "rz_rad"), m["r_rad"], strict=True))
            row["quality"] = tg.get("quality", "unjudged")
            rows.append(row)
    return rows
