import json
import os
import shutil
import tempfile
import time

import jax
import pytest

import jaxblur
from jaxblur.formats import problem

jax.config.update("jax_enable_x64", True)
# One on-disk compile cache for the session (`jaxblur.enable_compile_cache`), new and
# empty, removed at the end: the `jaxblur` commands that tests and notebooks run in
# subprocesses, and the notebooks' kernels (tests/test_notebooks.py), load what the suite
# compiled for the same sizes; nothing is written to the user's cache, and the suite does
# the same work wherever it runs. test_cli.py tests the cache itself in subprocesses with
# folders of their own. Under pytest-xdist the controller makes the folder and its workers
# (started after this import, with its environment) share it; the controller removes it
# when they are done.
_SHARED = "JAXBLUR_TESTS_CACHE"
_OWNER = _SHARED not in os.environ
if _OWNER:
    os.environ[_SHARED] = tempfile.mkdtemp(prefix="jaxblur-tests-xla-")
SESSION_CACHE = os.environ[_SHARED]
os.environ["JAXBLUR_CACHE_DIR"] = SESSION_CACHE
jaxblur.enable_compile_cache()


# The files that take longest (docs/results.md, "Test suite"), run first: pytest-xdist
# (`-n`, README) hands whole files to its workers in this order, so that no long file
# starts last while the other worker sits idle.
LONGEST_FIRST = (
    "test_cli.py",
    "test_notebooks.py",
    "test_pipeline.py",
    "test_sequence.py",
    "test_fit.py",
    "test_render.py",
    "test_experiments.py",
    "test_search.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within


def pytest_sessionfinish(session, exitstatus):
    if _OWNER:
        shutil.rmtree(SESSION_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def results_match_their_schema(request, tmp_path_factory):
    """Every result.json a test writes is checked against jaxblur/schemas/result.schema.json
    when the test ends: each JSON file with a "schema_version" written during the test
    under the session's temporary folders (where the tests, the commands they run and the
    notebooks' kernels write). A file that breaks the schema fails the test, naming the
    file and the key. A test that writes a broken result on purpose is marked
    `@pytest.mark.invalid_results`."""
    start = time.time() - 1.0  # file times may be coarser than the clock
    yield
    if request.node.get_closest_marker("invalid_results"):
        return
    for path in tmp_path_factory.getbasetemp().rglob("*.json"):
        try:
            if path.stat().st_mtime < start:
                continue
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # gone, or not JSON: not a result
        if isinstance(data, dict) and "schema_version" in data:
            why = problem(data, "result")
            assert why is None, f"{path} breaks result.schema.json: {why}"
