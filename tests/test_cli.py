"""The `jaxblur` command line, in process (`jaxblur.cli.main`): synth → fit → result.json,
a fit that does not converge, bad inputs as one-line errors naming the culprit, and demo.

The capture is the scene of test_fit.py (two dots, 6 px, 8 moments), written by
`jaxblur synth`, so the compiled fits are shared within a session.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import os
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from jaxblur import cli, enable_compile_cache
from jaxblur.camera import StereoRig
from jaxblur.formats import problem
from jaxblur.io import load_calibration, save_calibration

SYNTH_ARGS = ["--seed", "1", "--blur", "6", "--moments", "8", "--targets", "2"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "cap"
    assert cli.main(["synth", str(out), *SYNTH_ARGS]) == 0
    return out


def test_synth_then_fit_writes_the_result(folder, tmp_path, capsys):
    """`jaxblur fit --csv --plot`: result.json, self-describing (schema, conventions,
    settings, the calibration's hash, each moment's 3×3 covariance) and valid against its
    schema, the same paths as a CSV table that `jaxblur export` writes again from the
    JSON, all with a file's usual mode, and the figures beside result.json: an overview
    and one per dot."""
    capsys.readouterr()
    out = tmp_path / "res" / "result.json"
    table = tmp_path / "res" / "paths.csv"
    argv = ["fit", str(folder), "--out", str(out), "--csv", str(table), "--plot", "--quiet"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    figures = [out.parent / f"result_{n}.png" for n in ("overview", "dot_0", "dot_1")]
    assert printed.out.strip().splitlines() == [
        f"wrote {out}: 2 dots fitted (2 converged, 2 good), 0 skipped",
        f"wrote {table}",
        f"wrote {figures[0]} and 2 figure(s) of single dots beside it",
    ]
    res = json.loads(out.read_text())
    assert problem(res, "result") is None
    assert res["moments"] == 8 and len(res["targets"]) == 2
    assert all(t["converged"] for t in res["targets"])
    assert res["schema_version"] and res["complete"] is True
    assert res["conventions"]["rotation"].startswith("R(r) = Rz(rz) · Ry(ry) · Rx(rx)")
    assert res["settings"]["search"]["starts"] == "views"
    assert res["settings"]["fit"]["max_steps"] == 100 and res["settings"]["gain"] == "auto"
    assert len(res["calibration_sha256"]) == 64
    for m in res["targets"][0]["moments"]:
        cov = np.array(m["D_cov_mm2"])
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), m["D_sd_mm"], rtol=1e-9)
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(
        ["paths.csv", "result.json", *(f.name for f in figures)]
    )
    for f in figures:
        assert cv2.imread(str(f)) is not None, f
    for p in (out, table, *figures):
        assert p.stat().st_mode & 0o777 == 0o666 & ~_umask(), oct(p.stat().st_mode)
    rows = table.read_text().splitlines()
    assert rows[0].split(",") == list(cli.CSV_COLUMNS)
    assert len(rows) == 1 + 2 * 8
    again = tmp_path / "again.csv"
    assert cli.main(["export", str(out), "--csv", str(again)]) == 0
    assert again.read_text() == table.read_text()
    first = dict(zip(rows[0].split(","), rows[1].split(","), strict=True))
    D = res["targets"][0]["moments"][0]["D_mm"]
    assert [float(first[k]) for k in ("x_mm", "y_mm", "z_mm")] == D


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_outputs_are_checked_before_fitting(folder, tmp_path, capsys):
    """An --out that names a folder is refused at once, naming it, before any fitting
    (exit 3); so is an export of a file that is not a result."""
    capsys.readouterr()
    t0 = time.perf_counter()
    assert cli.main(["fit", str(folder), "--out", str(tmp_path), "--quiet"]) == 3
    assert time.perf_counter() - t0 < 5.0
    err = capsys.readouterr().err.strip()
    assert err == f"jaxblur fit: error: {tmp_path}: --out is a folder; give a file name"
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert cli.main(["export", str(bad), "--csv", str(tmp_path / "x.csv")]) == 3
    assert "not a jaxblur result.json" in capsys.readouterr().err


def test_version_and_usage(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("jaxblur 0.")
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", "x", "--moments", "0"])
    assert e.value.code == 2
    assert "--moments: '0' is not a positive integer" in capsys.readouterr().err


NONSENSE = [
    (["fit", "x", "--moments", "-3"], "--moments: '-3' is not a positive integer"),
    (["fit", "x", "--moments", "2.5"], "--moments: '2.5' is not a positive integer"),
    (["fit", "x", "--saturation", "0"], "--saturation: '0' is not a positive number"),
    (["fit", "x", "--saturation", "-4095"], "--saturation: '-4095' is not a positive number"),
    (["fit", "x", "--saturation", "inf"], "--saturation: 'inf' is not a positive number"),
    (["fit", "x", "--saturation", "nan"], "--saturation: 'nan' is not a positive number"),
    (["fit", "x", "--max-steps", "0"], "--max-steps: '0' is not a positive integer"),
    (["fit", "x", "--misfit-rms", "0"], "--misfit-rms: '0' is not a positive number"),
    (["fit", "x", "--arc-margin", "-1"], "--arc-margin: '-1' is not a number ≥ 0"),
    (["fit", "x", "--channel", "grey"], "--channel: invalid choice: 'grey'"),
    (["fit", "x", "--path", "line"], "--path: invalid choice: 'line'"),
    (["fit", "x", "-q", "-v"], "not allowed with argument"),
    (["fit", "x", "--plot", "fit.png"], "unrecognized arguments: fit.png"),
    (["synth", "o", "--seed", "1", "--blur", "-2"], "--blur: '-2' is not a number ≥ 0"),
    (["synth", "o", "--seed", "-1", "--blur", "6"], "--seed: '-1' is not an integer ≥ 0"),
    (["synth", "o", "--seed", "1", "--blur", "6", "--noise", "-1"], "--noise: '-1' is not"),
    (["synth", "o", "--seed", "1", "--blur", "6", "--targets", "0"], "--targets: '0' is not"),
    (["synth", "o", "--seed", "1", "--blur", "6", "--bits", "12"], "--bits: invalid choice"),
    (["demo", "--blur", "0"], "--blur: '0' is not a positive number"),
    (["demo", "--targets", "0"], "--targets: '0' is not a positive integer"),
]


@pytest.mark.parametrize("argv, message", NONSENSE, ids=[" ".join(a) for a, _ in NONSENSE])
def test_nonsense_is_a_usage_error(argv, message, capsys):
    """argparse refuses a value that makes no sense, at once, with exit status 2 and the
    flag named (before anything is read or imported for the work)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == cli.EXIT_USAGE == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: jaxblur") and message in err, err


def _parsers():
    top = cli.build_parser()
    subs = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    return {"jaxblur": top, **{f"jaxblur {k}": v for k, v in subs.choices.items()}}


@pytest.mark.parametrize("name", ["jaxblur", "jaxblur synth", "jaxblur fit", "jaxblur export"])
def test_every_flag_has_help_with_its_default_and_exit_codes(name):
    """Every option of every command has help text saying its default (or that it is
    required), and each command's --help ends with the exit codes."""
    parser = _parsers()[name]
    for action in parser._actions:
        if not action.option_strings or action.dest in ("help", "version"):
            continue
        text = action.help or ""
        assert "default" in text or "required" in text, (name, action.option_strings, text)
    text = parser.format_help()
    codes = text[text.index("exit status:") :]
    for code in ("0  every dot", "1  results written", "2  usage", "3  bad input", "4  internal"):
        assert code in codes, (name, codes)


def test_the_parser_knows_the_librarys_names():
    """The parser's copies of the library's choices (it imports no JAX to read them)."""
    from jaxblur.fit import PATH_MODELS
    from jaxblur.result import CSV_COLUMNS
    from jaxblur.search import STARTS

    assert cli.PATH_MODELS == PATH_MODELS
    assert set(cli.STARTS) == set(STARTS)
    assert cli.CSV_COLUMNS == CSV_COLUMNS


_NO_JAX = """
import sys
sys.argv = ["jaxblur", *sys.argv[1:]]
import jaxblur.cli
try:
    jaxblur.cli.main()
except SystemExit as e:
    assert e.code == 0, e.code
heavy = sorted(m for m in ("jax", "jaxlib", "cv2", "matplotlib") if m in sys.modules)
assert not heavy, heavy
import jaxblur
assert jaxblur.__version__ and "jax" not in sys.modules
jaxblur.Settings  # a public name imports its module, and JAX with float64
import jax
assert jax.config.jax_enable_x64
print("ok")
"""


@pytest.mark.parametrize("argv", [["--help"], ["fit", "--help"], ["export", "--help"]])
def test_help_imports_no_jax(argv):
    """`jaxblur --help` (and a command's) imports neither JAX nor OpenCV, so it answers at
    once; a public name of `jaxblur` imports its module on first use, with float64."""
    done = subprocess.run(
        [sys.executable, "-c", _NO_JAX, *argv], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("ok") and "usage: jaxblur" in done.stdout


def test_a_module_turns_on_float64_when_imported():
    """Any module of jaxblur that computes with JAX turns float64 on when it is imported
    by itself (here the lowest: rotations, the renderer, the relaxation kernels)."""
    code = (
        "import sys; import importlib; importlib.import_module(sys.argv[1]); "
        "import jax; assert jax.config.jax_enable_x64, sys.argv[1]"
    )
    for module in ("jaxblur.rotation", "jaxblur.render.target", "jaxblur.relax.results"):
        done = subprocess.run(
            [sys.executable, "-c", code, module], capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 0, done.stderr


# ---------------------------------------------------------------------------- progress
class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _events(crop_px=None):
    def fitted(k, converged=True):
        result = SimpleNamespace(steps=12 + k, converged=converged)
        return SimpleNamespace(id=k, model="arc", result=result)

    compiling = SimpleNamespace(stage="compiling", done=0, total=3, fitted=None, note="")
    if crop_px is not None:
        compiling.crop_px = crop_px
    return [
        compiling,
        *(SimpleNamespace(stage="fitted", done=k + 1, total=3, fitted=fitted(k)) for k in range(2)),
        SimpleNamespace(stage="fitted", done=3, total=3, fitted=fitted(2, False)),
        SimpleNamespace(stage="refit", done=0, total=3, fitted=None, note="again"),
        compiling,
    ]


@pytest.mark.parametrize("crop_px", [None, (64, 64)])
def test_progress_into_a_file_writes_lines_without_carriage_returns(crop_px):
    """Progress into a stream that is not a terminal: one plain line per event, the
    compile phase said as such, and no carriage return."""
    stream = io.StringIO()
    progress = cli.Progress("fitting dots", stream=stream)
    for event in _events(crop_px):
        progress(event)
    progress.close()
    text = stream.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    crops = " for 64×64 crops" if crop_px else ""
    assert lines[0] == (
        f"fitting dots: 0/3 dots, compiling the fit{crops} (the first dot; the others reuse it) …"
    )
    assert lines[1].startswith("fitting dots: 1/3 dots, ") and lines[1].endswith(
        "dot 0: arc, 12 steps"
    )
    assert lines[3].endswith("dot 2: arc, 14 steps, NOT converged")
    assert len(lines) == 5


def test_progress_on_a_terminal_is_a_tqdm_bar_that_shows_the_compile_phase():
    stream = _Terminal()
    progress = cli.Progress("fitting dots", stream=stream)
    events = _events((64, 64))
    progress(events[0])
    time.sleep(0.7)  # the clock runs while the first dot compiles
    assert "compiling the fit for 64×64 crops" in stream.getvalue()
    assert "0/3" in stream.getvalue()
    for event in events[1:4]:
        progress(event)
    progress.close()
    text = stream.getvalue()
    assert "3/3" in text and "NOT converged" in text and "\r" in text


def test_quiet_progress_writes_nothing():
    stream = io.StringIO()
    progress = cli.Progress("fitting dots", enabled=False, stream=stream)
    for event in _events():
        progress(event)
    assert stream.getvalue() == ""


def test_fit_that_does_not_converge_is_not_passed_off(folder, tmp_path, capsys):
    out = tmp_path / "result.json"
    capsys.readouterr()
    with pytest.warns(UserWarning, match="did not converge") as record:
        rc = cli.main(
            [
                "fit",
                str(folder),
                "--out",
                str(out),
                "--max-steps",
                "2",
                "--starts",
                "ends",
                "--quiet",
            ]
        )
    assert rc == 1
    assert len([w for w in record if "did not converge" in str(w.message)]) == 2
    assert "(0 converged, 0 good)" in capsys.readouterr().out
    res = json.loads(out.read_text())
    assert [t["converged"] for t in res["targets"]] == [False, False]


def test_batch_fit_matches_the_one_by_one_fit(folder, tmp_path):
    """`jaxblur fit --batch` (every dot in one vmapped `fit_batch`, sharded over the
    devices, a race's starts in threads) writes the paths of the dot-by-dot fit, and
    compiles the vmapped stage (which bounds its fits too) once: every batch of the run,
    the later ones of fewer dots included, is padded to one size and placed alike
    (`fit.placed`)."""
    from jaxblur import fit

    programs = (fit._stage_batch_jit._cached,)
    before = [p._cache_size() for p in programs]
    paths = {}
    for name, extra in (("each", []), ("batch", ["--batch"])):
        out = tmp_path / name / "result.json"
        argv = ["fit", str(folder), "--out", str(out), "--quiet", *extra]
        if extra:
            with pytest.warns(UserWarning, match="on CPU is no faster"):
                assert cli.main(argv) == 0
        else:
            assert cli.main(argv) == 0
        res = json.loads(out.read_text())
        paths[name] = np.array([[m["D_mm"] for m in t["moments"]] for t in res["targets"]])
    grown = [p._cache_size() - n for p, n in zip(programs, before, strict=True)]
    assert grown[0] <= 1, f"vmapped stage compiled {grown[0]} times"
    assert paths["batch"].shape == paths["each"].shape == (2, 8, 3)
    assert np.max(np.abs(paths["batch"] - paths["each"])) < 1e-3


def _drop_key(path, key: str) -> None:
    """Rewrite an OpenCV calibration file without `key`."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    nodes = {k: fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T")}
    fs.release()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in nodes.items():
        if k != key:
            fs.write(k, v)
    fs.startWriteStruct("image_size", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
    fs.write("", 1920)
    fs.write("", 1080)
    fs.endWriteStruct()
    fs.release()


def _resize_calibration(path) -> None:
    rig = load_calibration(path)
    save_calibration(path, StereoRig(rig.left, rig.right, (1280, 720)))


def _blank_left(path) -> None:
    rng = np.random.default_rng(0)
    blank = np.clip(np.rint(20.0 + 2.0 * rng.standard_normal((1080, 1920))), 0, 255)
    cv2.imwrite(str(path / "left.png"), blank.astype(np.uint8))


def _without_dot(path, k: int, half: int = 25) -> None:
    """Paint target k of a synthetic capture (truth.json) out of both images: a square of
    the background's level around its streak's centre."""
    truth = json.loads((path / "truth.json").read_text())
    for side in ("left", "right"):
        image = cv2.imread(str(path / f"{side}.png"), cv2.IMREAD_UNCHANGED)
        u, v = (int(round(x)) for x in truth["targets"][k][f"{side}_px"])
        image[v - half : v + half, u - half : u + half] = round(truth["background"])
        cv2.imwrite(str(path / f"{side}.png"), image)


BAD_INPUTS = {
    # name: (how to break a copy of the capture, what the one-line error must name)
    "missing folder": (lambda p: shutil.rmtree(p), ["{p}", "not found"]),
    "missing capture.json": (lambda p: (p / "capture.json").unlink(), ["capture.json"]),
    "malformed capture.json": (
        lambda p: (p / "capture.json").write_text('{"target": '),
        ["capture.json", "not valid JSON"],
    ),
    "capture.json key": (
        lambda p: (p / "capture.json").write_text(
            json.dumps({"target": {"kind": "dot", "radius_mm": -5.0, "polarity": "bright"}})
        ),
        ["capture.json", "`target.radius_mm`"],
    ),
    "calibration key": (
        lambda p: _drop_key(p / "calibration.yaml", "T"),
        ["calibration.yaml", "missing key `T`"],
    ),
    "image size": (
        lambda p: _resize_calibration(p / "calibration.yaml"),
        ["calibration.yaml", "[1280, 720]", "1920×1080"],
    ),
    "missing image": (lambda p: (p / "right.png").unlink(), ["right.png", "not found"]),
    "no dot": (lambda p: _blank_left(p), ["left.png", "no bright dot found"]),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_naming_it(folder, tmp_path, capsys, case):
    broken = tmp_path / "cap"
    shutil.copytree(folder, broken)
    breaker, names = BAD_INPUTS[case]
    breaker(broken)
    capsys.readouterr()
    assert cli.main(["fit", str(broken), "--quiet"]) == cli.EXIT_BAD_INPUT == 3
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxblur fit: error: ")
    for name in names:
        assert name.format(p=broken) in lines[0], (name, lines[0])
    assert not (broken / "result.json").exists()


def test_workers_and_gain_are_checked(folder, capsys):
    with pytest.raises(SystemExit):
        cli.main(["fit", str(folder), "--workers", "0"])
    assert "--workers: '0' is not a positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["fit", str(folder), "--gain", "-0.1"])
    assert "--gain: '-0.1' is not 'auto', 'none' or a number ≥ 0" in capsys.readouterr().err


def test_demo_prints_the_table(tmp_path, capsys):
    capsys.readouterr()
    argv = ["demo", "--targets", "1", "--blur", "6", "--moments", "8", "--quiet"]
    assert cli.main([*argv, "--keep", str(tmp_path / "demo")]) == 0
    assert (tmp_path / "demo" / "result.json").is_file()  # checked against its schema
    out = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(out) if line.split()[:3] == ["dot", "initial", "mm"])
    assert out[head].split() == ["dot", "initial", "mm", "fitted", "mm", "CRLB", "mm"] + [
        "model",
        "steps",
        "conv",
        "s",
    ]
    row = out[head + 1].split()
    assert row[0] == "0" and row[6] == "True"
    assert row[4] == "arc" or row[4] in {f"poly{d}" for d in (2, 4, 6)}, row
    initial, fitted, crlb = map(float, row[1:4])
    assert fitted <= 3.0 * crlb and fitted <= initial / 5.0


def test_a_second_process_loads_its_compilations_from_the_cache(tmp_path):
    """`jaxblur` keeps compiled functions in $JAXBLUR_CACHE_DIR: the first run of a
    command writes them, a second run of the same work compiles nothing new (no new
    entry) and writes the same output. Empty, no cache. (This suite's own cache is a
    folder of the session's, tests/conftest.py.)"""
    cache = tmp_path / "cache"
    env = os.environ | {"JAXBLUR_CACHE_DIR": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    def synth(out):
        cmd = [sys.executable, "-m", "jaxblur.cli", "synth", str(out), "--seed", "2"]
        done = subprocess.run(
            [*cmd, "--blur", "6", "--moments", "8"], env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        return sorted(p.name for p in cache.iterdir())

    first = synth(tmp_path / "a")
    assert first  # the renderer's compilations, written
    assert synth(tmp_path / "b") == first  # all loaded: nothing compiled anew
    assert (tmp_path / "a" / "left.png").read_bytes() == (tmp_path / "b" / "left.png").read_bytes()
    off = subprocess.run(
        [sys.executable, "-c", "import jaxblur; print(jaxblur.enable_compile_cache())"],
        env=env | {"JAXBLUR_CACHE_DIR": ""},
        capture_output=True,
        text=True,
    )
    assert off.returncode == 0 and off.stdout.strip() == "None", off.stderr
    assert str(enable_compile_cache()) == os.environ["JAXBLUR_CACHE_DIR"]  # the session's


# ---------------------------------------------------------------------------- a rig's own files
def _paths(result_json) -> np.ndarray:
    res = json.loads(result_json.read_text())
    return np.array([[m["D_mm"] for m in t["moments"]] for t in res["targets"]])


def _rig_layout(folder, out, scale: float = 1.0, depth=np.uint8, capture_extra=None) -> None:
    """The capture of `folder` in the layout of a stereo rig and OpenCV's stereo_calib
    sample: colour TIFFs (the gray levels, times `scale` and clipped to 4095 when scaled, in
    the red channel, other data in green and blue) under cam0/ and cam1/, intrinsics.yml
    (M1 D1 M2 D2) and extrinsics.yml (R T R1 R2 P1 P2 Q), no image_size."""
    rig = load_calibration(folder / "calibration.yaml")
    R, T = rig.relative_pose()
    for sub in ("cam0", "cam1"):
        (out / sub).mkdir(parents=True)
    top = 4095 if scale != 1.0 else np.iinfo(depth).max
    for side, sub in (("left", "cam0"), ("right", "cam1")):
        gray = cv2.imread(str(folder / f"{side}.png"), cv2.IMREAD_UNCHANGED).astype(float)
        red = np.clip(np.rint(gray * scale), 0, top).astype(depth)
        bgr = np.stack([np.full_like(red, 7), red // 2, red], axis=-1)  # OpenCV's order
        assert cv2.imwrite(str(out / sub / "frame_000123.tiff"), bgr)
    fs = cv2.FileStorage(str(out / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for name, cam in (("1", rig.left), ("2", rig.right)):
        fs.write(f"M{name}", np.asarray(cam.K, float))
        fs.write(f"D{name}", np.asarray(cam.dist, float).reshape(1, -1))
    fs.release()
    fs = cv2.FileStorage(str(out / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", R)
    fs.write("T", T.reshape(3, 1))
    for extra in ("R1", "R2", "P1", "P2", "Q"):
        fs.write(extra, np.eye(3 if extra[0] == "R" else 4)[: 3 if extra[0] == "P" else None])
    fs.release()
    cj = json.loads((folder / "capture.json").read_text())
    cj.update(
        images={"left": "cam0/frame_000123.tiff", "right": "cam1/frame_000123.tiff"},
        calibration=["intrinsics.yml", "extrinsics.yml"],
        channel="red",
        **(capture_extra or {}),
    )
    (out / "capture.json").write_text(json.dumps(cj))


def test_a_rigs_own_files_fit_as_the_canonical_layout(folder, tmp_path, capsys):
    """Colour TIFFs under cam0/ and cam1/ read through their red channel, OpenCV's
    intrinsics.yml + extrinsics.yml read together without image_size: the same paths as
    the canonical layout of the same capture (the same pixels and calibration). Its
    progress, into a stream that is not a terminal, is plain lines: the compile phase,
    then one line a dot, and no carriage return."""
    rig = tmp_path / "rig"
    _rig_layout(folder, rig)
    ref = tmp_path / "ref.json"
    assert cli.main(["fit", str(folder), "--out", str(ref), "--quiet"]) == 0
    out = tmp_path / "rig.json"
    capsys.readouterr()
    assert cli.main(["fit", str(rig), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    progress = [line for line in err.splitlines() if line.startswith("fitting dots: ")]
    assert progress[0].startswith("fitting dots: 0/2 dots, compiling the fit"), err
    assert [line.split(",")[0] for line in progress[1:3]] == [
        "fitting dots: 1/2 dots",
        "fitting dots: 2/2 dots",
    ]
    np.testing.assert_allclose(_paths(out), _paths(ref), rtol=0, atol=1e-6)


def test_a_12_bit_camera_in_16_bit_files_is_masked_at_its_saturation(folder, tmp_path):
    """The capture's gray levels × 24 in 16-bit files, clipped at 4095 as a 12-bit sensor
    clips (the dots' cores saturate). With `"saturation": 4095` the clipped pixels are
    masked, the dots fitted near the truth and warned about as saturated; without it, a
    warning names the clip."""
    truth = json.loads((folder / "truth.json").read_text())
    true_paths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
    rig = tmp_path / "rig12"
    _rig_layout(folder, rig, scale=24.0, depth=np.uint16, capture_extra={"saturation": 4095})
    out = tmp_path / "r12.json"
    rc = cli.main(["fit", str(rig), "--out", str(out), "--quiet"])
    res = json.loads(out.read_text())
    # A dot with most of its streak clipped is "suspect" for that alone (exit 1), and
    # fitted all the same.
    assert rc == (0 if all(t["quality"] == "good" for t in res["targets"]) else 1)
    for tg, D in zip(res["targets"], _paths(out), strict=True):
        assert "saturated" in tg["flags"]
        assert {w["code"] for w in tg["warnings"]} <= {"saturated"}, tg["warnings"]
        assert "saturated" in {w["code"] for w in tg["warnings"]}
        err = min(float(np.mean(np.linalg.norm(D - Dt, axis=1))) for Dt in true_paths)
        err = min(err, *(float(np.mean(np.linalg.norm(D[::-1] - Dt, axis=1))) for Dt in true_paths))
        assert err <= 0.05 and err <= 3.0 * tg["crlb_mm"], (err, tg["crlb_mm"])
    cj = json.loads((rig / "capture.json").read_text())
    del cj["saturation"]
    (rig / "capture.json").write_text(json.dumps(cj))
    with pytest.warns(UserWarning, match="4095"):
        from jaxblur.io import load_capture

        load_capture(rig)


def test_a_wrong_radius_is_suspect_and_exits_1(folder, tmp_path, capsys, monkeypatch):
    """capture.json says 5.5 mm for the 5 mm dot (the scene's second; the first painted
    out): the model cannot explain the crops, the dot is "suspect" with a misfit warning,
    results are still written, and the exit status is 1 with a line naming the dot. The
    misfit's residuals grow with the signal, and the auto gain would read them as shot
    noise and weight them away (measured: with the refusal off, the dot is left without
    its misfit warning); they do not reach the dot's plateau as shot noise would, so the
    gain is refused (`Settings.auto_gain_plateau`). The verdict reads the crops and the
    kept fit, however the search found it: the streak-end start alone, without the rival
    and loop races that a misfit sets off."""
    from jaxblur import search

    fast = functools.partial(search.SearchSettings, rival_misfit=np.inf, loop_misfit=np.inf)
    monkeypatch.setattr(search, "SearchSettings", fast)
    wrong = tmp_path / "wrong"
    shutil.copytree(folder, wrong)
    _without_dot(wrong, 0)  # a misfit dot takes ≈ 30 s of LM steps: one is enough
    cj = json.loads((wrong / "capture.json").read_text())
    cj["target"]["radius_mm"] = 5.5  # 6 mm would grow the Jacobian ring: a compilation
    (wrong / "capture.json").write_text(json.dumps(cj))
    out = tmp_path / "wrong.json"
    capsys.readouterr()
    with pytest.warns(UserWarning, match="residual RMS"):
        rc = cli.main(["fit", str(wrong), "--out", str(out), "--starts", "ends", "--quiet"])
    assert rc == 1
    res = json.loads(out.read_text())
    (tg,) = res["targets"]
    assert tg["quality"] == "suspect", tg["warnings"]
    assert "misfit" in {w["code"] for w in tg["warnings"]}
    assert "is suspect (misfit" in capsys.readouterr().err


def test_a_capture_with_every_dot_skipped_writes_why_and_exits_1(folder, tmp_path, monkeypatch):
    """Where no dot can be measured (here every blob is a touching pair, as
    `pipeline.fit_capture` reports it), `jaxblur fit` still writes result.json, with no
    targets and the skipped dots' reasons, and exits 1 (results written, not all good)."""
    import jaxblur.pipeline

    reason = {"id": 0, "reason": "touching", "left_px": [900.0, 500.0], "detail": "two maxima"}
    monkeypatch.setattr(jaxblur.pipeline, "fit_capture", lambda *a, **k: ([], [reason]))
    out = tmp_path / "none.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--quiet"]) == 1
    res = json.loads(out.read_text())
    assert res["targets"] == [] and res["skipped"] == [reason]
