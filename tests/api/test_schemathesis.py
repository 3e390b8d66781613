"""Property-based fuzzing of the whole API from its live OpenAPI document (schemathesis).

A dedicated server per backend (so that fuzzed writes do not meet the other tests' data), with an
admin key so that every operation is reachable, with valid and with invalid data. Checks: no 5xx, documented status codes, content
types and headers, and response bodies that conform to the schema. Revoking keys is left out: the
fuzzer would revoke its own key and test nothing after that; so is the job event stream, which on a
job that no worker runs stays open for as long as the fuzzer's `max_seconds` asks (that is its contract).

The examples are the same on every run (hypothesis' derandomize), so that a CI failure reproduces;
`REFIT_FUZZ_SEED=<int> make test PYTEST_ARGS="-k schema"` draws other ones.
"""

from __future__ import annotations

import os

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, seed, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import CHECKS as REGISTERED_CHECKS
from schemathesis.checks import load_all_checks

from servers import BOOTSTRAP_KEY, TEST_LIMITS, database_for, start_api

pytestmark = [pytest.mark.services, pytest.mark.slow]
#: Examples per operation, generation mode (valid and invalid data) and backend.
MAX_EXAMPLES = 12
#: None: the fixed examples; an integer: hypothesis draws with this seed
FUZZ_SEED = int(os.environ["REFIT_FUZZ_SEED"]) if os.environ.get("REFIT_FUZZ_SEED") else None


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def fuzz_server(request, tmp_path_factory):
    workdir = tmp_path_factory.mktemp(f"fuzz-{request.param}")
    server = start_api(database_for(request, workdir, "refit_fuzz"), workdir, **TEST_LIMITS)
    yield server
    if server.process.poll() is not None:
        pytest.fail(f"the server died during fuzzing:\n{server.log()}")
    server.stop()
    errors = [line for line in server.log().splitlines() if "Traceback" in line or "ERROR" in line]
    assert not errors, f"the server logged errors while fuzzed:\n{server.log()[-4000:]}"


load_all_checks()
#: Every check schemathesis has (server errors; conformance of status, content type, headers and body;
#: negative data rejected, positive data accepted, missing headers, unsupported methods, Allow, use
#: after free, availability, ignored auth, object-level authorisation).
CHECKS = REGISTERED_CHECKS.get_all()
#: Operations whose input the schema cannot fully describe, so positive_data_acceptance is left out
#: there: a geometry the schema admits can still fail the checks no JSON schema can say (a clearance
#: wider than the part), an id given in a body or a `reference` must exist, and a key's `expires_at`
#: must be in the future (no JSON schema says "after now"). Their 422 names the
#: field by contract, and each operation documents it. Everywhere else (cursors included) every
#: value the schema admits is accepted.
SEMANTIC_422 = {
    ("POST", "/api/v1/objects"), ("POST", "/api/v1/objects/preview"), ("POST", "/api/v1/controllers"),
    ("POST", "/api/v1/reconfigurations"), ("GET", "/api/v1/objects/{object_id}/etcl"),
    ("POST", "/api/v1/controllers/{controller_id}/train"), ("POST", "/api/v1/keys"),
}


def _checks(op) -> list:  # noqa: ANN001
    if (op.method.upper(), op.path) in SEMANTIC_422:
        return [c for c in CHECKS if c.__name__ != "positive_data_acceptance"]
    return CHECKS


def test_api_conforms_to_its_schema(fuzz_server):
    # schemathesis' own pytest integration (from_fixture) does not run under pytest 9, so each
    # operation's hypothesis strategy is driven here; a failure names the operation and the case.
    schema = schemathesis.openapi.from_url(f"{fuzz_server.base_url}/openapi.json")
    schema = schema.exclude(method="DELETE", path="/api/v1/keys/{key_id}")
    schema = schema.exclude(method="GET", path="/api/v1/reconfigurations/{job_id}/events")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    failures = []
    cases = [(op, mode) for op in operations for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)]
    for op, mode in cases:

        @given(case=op.as_strategy(generation_mode=mode))
        @settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None,
                  derandomize=FUZZ_SEED is None)
        def run(case):
            case.call_and_validate(base_url=fuzz_server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, checks=_checks(op),
                                   timeout=30)

        if FUZZ_SEED is not None:
            run = seed(FUZZ_SEED)(run)

        try:
            run()
        except Unsatisfiable:  # no invalid input exists for an operation without parameters (health, metrics)
            assert mode is GenerationMode.NEGATIVE
        except Exception as exc:  # collect every operation's failure, then report them together
            failures.append(f"{op.method.upper()} {op.path} ({mode.value}): {exc}")
    assert not failures, "\n\n".join(failures)
    served = httpx.get(f"{fuzz_server.base_url}/api/v1/metrics").text
    total = sum(float(line.rsplit(" ", 1)[1]) for line in served.splitlines() if line.startswith("refit_http_requests_total{"))
    assert total >= 4 * len(cases), f"only {total} requests reached the server"
