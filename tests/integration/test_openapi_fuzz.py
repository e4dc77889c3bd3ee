"""The served bench against its own OpenAPI document (issue 9): schemathesis generates requests
for every operation from the schema, and no answer may be a server error (5xx) or break the
schema it declares. Bounded: a few examples per operation, on a bench of its own that writes
under a temporary directory (the fuzzer starts recordings and runs, e-stops, deletes)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance
from schemathesis.core.failures import FailureGroup

from tests.conftest import Served, serve, sim_bench_file

EXAMPLES_PER_OPERATION = 4


@pytest.fixture(scope="module")
def fuzzed_bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("fuzz")
    with serve(tmp, sim_bench_file(tmp)) as served:
        yield served


def _fuzz(operation: Any, base_url: str) -> str | None:
    """The first failure of ``operation`` (its message), or None."""

    @given(operation.as_strategy())
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def check(case: schemathesis.Case) -> None:
        case.call_and_validate(
            base_url=base_url,
            checks=[not_a_server_error, response_schema_conformance],
            timeout=30.0,
        )

    try:
        check()
    except (Exception, FailureGroup) as exc:  # the checks' failures, grouped
        causes = getattr(exc, "exceptions", ())
        return f"{operation.label}: {exc}" + "".join(f"\n  {c!r}"[:3000] for c in causes)
    return None


def test_no_server_error_and_every_answer_fits_its_schema(fuzzed_bench: Served) -> None:
    schema = schemathesis.openapi.from_url(f"{fuzzed_bench.url}/openapi.json")
    failures, count = [], 0
    for result in schema.get_all_operations():
        operation = result.ok()
        count += 1
        failure = _fuzz(operation, fuzzed_bench.url)
        if failure is not None:
            failures.append(failure)
    assert count > 40  # every router's operations are in the document
    assert not failures, "\n\n".join(failures)
