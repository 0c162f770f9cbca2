"""Where the test suite's time goes: the XLA compilations each test pays, by test.

A pytest plugin and its report. Loaded into the suite (every xdist worker loads it too),
it turns on JAX's compile log and counts, per test, the XLA compilations of that process
(name and seconds), the persistent-cache hits and the tracing time, and writes them to
$SUITE_COMPILES_DIR/compiles_<worker>.json when the process ends. Compilations in the
subprocesses that tests start (`jaxblur` commands, notebook kernels) are not seen; a
module-scoped fixture's are counted with the first test that uses it.

    SUITE_COMPILES_DIR=/tmp/sc PYTHONPATH=experiments python -m pytest -q -p suite_compiles
    python experiments/suite_compiles.py /tmp/sc          # the report

The report: the totals, the tests with the most XLA time (with their compilations of more
than 5 s), and the programs with the most XLA time over the suite.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
import sys
import time
from pathlib import Path

_XLA = re.compile(r"Finished XLA compilation of (\S+) in ([0-9.]+) sec")
_HIT = re.compile(r"Persistent compilation cache hit for '([^']+)'")
_TRACE = re.compile(r"Finished tracing (\S+) for jit in ([0-9.]+) sec")
_LOGGERS = ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler", "jax._src.pjit")

_rows: dict[str, dict] = {}
_now = {"id": "<collection>", "t": 0.0}


def _row(nodeid: str) -> dict:
    return _rows.setdefault(nodeid, {"xla": [], "hits": 0, "tracing_s": 0.0, "wall_s": 0.0})


class _Log(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        msg, row = record.getMessage(), _row(_now["id"])
        if m := _XLA.search(msg):
            row["xla"].append((m.group(1), float(m.group(2))))
        elif _HIT.search(msg):
            row["hits"] += 1
        elif m := _TRACE.search(msg):
            row["tracing_s"] += float(m.group(2))


def pytest_configure(config) -> None:
    import jax

    jax.config.update("jax_log_compiles", True)
    handler = _Log(level=logging.DEBUG)
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG)


def pytest_runtest_logstart(nodeid, location) -> None:
    _now.update(id=nodeid, t=time.time())


def pytest_runtest_logfinish(nodeid, location) -> None:
    _row(nodeid)["wall_s"] = time.time() - _now["t"]
    _now["id"] = "<between tests>"


def pytest_unconfigure(config) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")  # "main": the controller
    folder = Path(os.environ.get("SUITE_COMPILES_DIR", "."))
    folder.mkdir(parents=True, exist_ok=True)
    rows = {k: v for k, v in _rows.items() if v["xla"] or v["hits"] or v["tracing_s"]}
    (folder / f"compiles_{worker}.json").write_text(json.dumps(rows))


def report(folder: Path) -> None:
    per_test, per_program, count = [], collections.Counter(), collections.Counter()
    for path in sorted(folder.glob("compiles_*.json")):
        for nodeid, row in json.loads(path.read_text()).items():
            xla = sum(t for _, t in row["xla"])
            big = [(n, round(t, 1)) for n, t in row["xla"] if t > 5.0]
            per_test.append((xla, nodeid, row, big))
            for n, t in row["xla"]:
                per_program[n] += t
                count[n] += 1
    per_test.sort(key=lambda x: -x[0])
    total = sum(x[0] for x in per_test)
    tracing = sum(x[2]["tracing_s"] for x in per_test)
    n = sum(len(x[2]["xla"]) for x in per_test)
    print(f"{n} XLA compilations, {total:.0f} s; tracing {tracing:.0f} s")
    print("\n| XLA s | compilations | cache hits | test | compilations > 5 s |")
    print("| --- | --- | --- | --- | --- |")
    for xla, nodeid, row, big in per_test[:25]:
        print(f"| {xla:.1f} | {len(row['xla'])} | {row['hits']} | {nodeid} | {big} |")
    print("\n| XLA s | compilations | program |")
    print("| --- | --- | --- |")
    for name, t in per_program.most_common(15):
        print(f"| {t:.1f} | {count[name]} | {name} |")


if __name__ == "__main__":
    report(Path(sys.argv[1] if len(sys.argv) > 1 else "."))
