"""The order `make test` hands modules to its xdist workers (tests/conftest.py), and which modules
upload CAD files (their servers start CAD workers with them: tests/browser/conftest.py)."""

#: Modules by their wall time, longest first (pytest's JUnit times in the first `-n 4` run, at load 15;
#: docs/benchmarks.md, "The test suite"). A module not listed keeps its place after these; the list need
#: not be exact, only long enough that nothing much longer than its last entry is left out.
SLOW_MODULES = [
    "tests/pipeline/test_cluster.py",
    "tests/pipeline/test_embedded.py",
    "tests/test_readme.py",
    "tests/pipeline/test_schedule_fanout.py",
    "tests/api/test_security.py",
    "tests/sim/test_sim_cli.py",
    "tests/cli/test_service_cli.py",
    "tests/learning/test_schedule.py",
    "tests/api/test_schemathesis.py",
    "tests/browser/test_live_job.py",
    "tests/artefact/test_runtime_in_simulation.py",
    "tests/learning/test_on_mujoco.py",
    "tests/deploy/test_wheel.py",
    "tests/security/test_hostile_load.py",
    "tests/cli/test_serve_shutdown.py",
]

#: Modules that upload or import CAD files, run last. The API's CAD workers run at nice 5 (10 until this stop) and must load
#: OpenCASCADE within 60 s (app/cad/isolation.py, START_TIMEOUT_S); beside the MuJoCo-heavy modules above
#: on 2 cores they got too little CPU for that (every failure of the first `-n 4` run, at load 15, was a
#: CAD worker that did not start or an upload that timed out waiting for one). Last, they run beside
#: each other and the short modules. Their servers start their CAD workers with the API, as the
#: default does (tests/servers.py, `cad_prestart`).
CAD_MODULES = [
    "tests/api/test_objects_cad.py",
    "tests/security/test_cad_hostile.py",
    "tests/cli/test_geometry_import_cli.py",
    "tests/browser/test_cad_form.py",
    "tests/browser/test_object_page.py",
    "tests/cad/test_isolation.py",
    "tests/cad/test_import.py",
]
