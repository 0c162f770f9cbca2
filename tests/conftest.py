import json
import os
import time

import jax
import pytest

import jaxblur  # noqa: F401
from jaxblur.formats import problem

jax.config.update("jax_enable_x64", True)
# The in-process `jaxblur` commands of the tests compile without the on-disk cache
# (`jaxblur.enable_compile_cache`): no writes to the user's cache, and the same work
# wherever the suite runs. test_cli.py tests the cache in subprocesses.
os.environ["JAXBLUR_CACHE_DIR"] = ""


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
