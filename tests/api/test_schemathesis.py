"""Property-based fuzzing of the whole API from its live OpenAPI document (schemathesis).

A dedicated server per backend (so that fuzzed writes do not meet the other tests' data), with an
admin key so that every operation is reachable, with valid and with invalid data. Checks: every one
schemathesis has (no 5xx, documented status codes, content types and headers, response bodies that
conform to the schema, invalid data refused, valid data accepted: see SEMANTIC_FIELDS for the few
refusals no schema can state). Revoking keys is left out: the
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
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import CHECKS as REGISTERED_CHECKS
from schemathesis.checks import load_all_checks

from api.helpers import weights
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
POSITIVE_DATA_ACCEPTANCE = next(c for c in CHECKS if c.__name__ == "positive_data_acceptance")
#: The refusals no schema can state, per operation: there a schema-valid request may still get a 422, but
#: only one whose every `errors[].field` starts with one of these (everywhere else, and for every other
#: field there, `positive_data_acceptance` holds as schemathesis has it: an id that names nothing is a
#: 404, a conflict with stored state a 409).
SEMANTIC_FIELDS = {
    # the geometry's own checks (a clearance wider than the part, a self-intersecting outline, a radius
    # below the smallest size once in mm) and what a CAD reader finds in the file's bytes (not a closed
    # mesh; a DXF needs a depth; a mesh's axis must be a non-zero direction)
    ("POST", "/api/v1/objects"): ("section", "clearance_mm", "depth_mm", "file", "axis"),
    ("POST", "/api/v1/objects/preview"): ("section", "clearance_mm", "depth_mm", "file", "axis"),
    # the schema says each part is safetensors (the fuzzer sends real safetensors files below), but not
    # that actor and critic are one agent (the critic reads the actor's observation and action, with its
    # widths), nor that a declared `metrics.network` agrees with the weights
    ("POST", "/api/v1/controllers"): ("actor", "critic", "metrics.network"),
    # no JSON schema compares a date with the clock: a key that would expire in the past is refused
    ("POST", "/api/v1/keys"): ("expires_at",),
}


#: The parts the schema names `application/vnd.safetensors` get safetensors files: an actor and a critic of
#: one small agent (tests/api/helpers.py), so that a draw is sometimes a whole agent (201) and sometimes
#: two actors (a 422 naming the part, which no schema can rule out).
schemathesis.openapi.media_type("application/vnd.safetensors", st.sampled_from([weights(1), weights(2, "critic")]))


def _semantic_positive_data_acceptance(fields: tuple[str, ...]):  # noqa: ANN202
    """positive_data_acceptance, except for a 422 naming only `fields` (or paths below them)."""

    def positive_data_acceptance(ctx, response, case):  # noqa: ANN001, ANN202 - schemathesis' check signature
        if response.status_code == 422 and case.meta is not None and case.meta.generation.mode.is_positive:
            named = [e["field"] for e in response.json().get("errors", [])]
            if named and all(any(n == f or n.startswith(f"{f}.") for f in fields) for n in named):
                return None
        return POSITIVE_DATA_ACCEPTANCE(ctx, response, case)

    return positive_data_acceptance


def _checks(op) -> list:  # noqa: ANN001
    fields = SEMANTIC_FIELDS.get((op.method.upper(), op.path))
    if fields is None:
        return CHECKS
    return [c if c is not POSITIVE_DATA_ACCEPTANCE else _semantic_positive_data_acceptance(fields) for c in CHECKS]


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
        # schemathesis' FailureGroup is a BaseExceptionGroup, which `except Exception` lets through
        except (Exception, BaseExceptionGroup) as exc:  # collect every operation's failure, then report them together
            failures.append(f"{op.method.upper()} {op.path} ({mode.value}): {exc}")
    assert not failures, "\n\n".join(failures)
    served = httpx.get(f"{fuzz_server.base_url}/api/v1/metrics").text
    total = sum(float(line.rsplit(" ", 1)[1]) for line in served.splitlines() if line.startswith("refit_http_requests_total{"))
    assert total >= 4 * len(cases), f"only {total} requests reached the server"
