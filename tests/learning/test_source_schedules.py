"""Step 15, item 1: every seed source carries a searched schedule for its own object, verified by the
manifest and registered as the controller's metrics (with whether it beats its best constant)."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from app.cli import app
from app.learning.seed_registry import DEFAULT_ROOT, SCHEDULE_FILE, verify_seed, write_manifest
from app.registry.db import Database
from app.registry.models import Base, Controller
from app.registry.seed import register_seed
from app.registry.store import LocalArtefactStore


@pytest.fixture(scope="module")
def one_source_registry(tmp_path_factory):
    """A seed registry of one source (A4, a triangle: cheap episodes) and its group's target, with a
    schedule searched by the CLI on a tiny budget (what is checked is the plumbing, not the figure)."""
    root = tmp_path_factory.mktemp("seed")
    for d in ("A/4", "A/5"):
        shutil.copytree(DEFAULT_ROOT / d, root / d, ignore=shutil.ignore_patterns(SCHEDULE_FILE))
    write_manifest(root)
    res = CliRunner().invoke(app, ["seed", "schedules", "--root", str(root), "--episodes", "48", "--scan-starts", "1",
                                   "--eval-starts", "4", "--workers", "1"])
    assert res.exit_code == 0, res.output
    return root, json.loads(res.output[res.output.index("{"):])


def test_only_sources_get_a_schedule_and_the_manifest_pins_it(one_source_registry):
    root, out = one_source_registry
    assert out["sources"] == 1 and out["per_source"][0]["label"] == 4  # the group's target (5) is no source
    assert (root / "A/4" / SCHEDULE_FILE).is_file() and not (root / "A/5" / SCHEDULE_FILE).exists()
    record = json.loads((root / "A/4" / SCHEDULE_FILE).read_text())
    assert record["search"]["episodes"] == 48 and record["scan"]["stable_limit"] > 0
    assert record["beats_best_constant"] == (record["vs_best_constant"]["interval_90"][0] > 0)
    manifest = verify_seed(root)
    assert SCHEDULE_FILE in next(a for a in manifest["agents"] if a["label"] == 4)["files"]
    assert manifest["build"]["schedules"]["per_source"][0]["group"] == "A"


def test_a_tampered_schedule_is_refused(one_source_registry, tmp_path):
    root, _ = one_source_registry
    copy = tmp_path / "seed"
    shutil.copytree(root, copy)
    f = copy / "A/4" / SCHEDULE_FILE
    f.write_text(f.read_text().replace('"contact_lateral": 0', '"contact_lateral": 1', 1) + " ")
    with pytest.raises(ValueError, match="schedule.json does not match its sha256"):
        verify_seed(copy)


def test_registered_sources_carry_their_schedule(one_source_registry, tmp_path):
    root, _ = one_source_registry
    db = Database(f"sqlite:///{tmp_path / 'r.sqlite3'}")
    Base.metadata.create_all(db.engine)
    assert register_seed(db, LocalArtefactStore(tmp_path / "store"), root)["controllers"] == 1
    with db.session() as s:
        (c,) = s.query(Controller).all()
    record = json.loads((root / "A/4" / SCHEDULE_FILE).read_text())
    assert c.metrics["schedule"]["parameters"] == record["schedule"]["parameters"]
    assert c.metrics["schedule_search"]["stable_limit"] == record["scan"]["stable_limit"]
    assert c.metrics["schedule_search"]["beats_best_constant"] == record["beats_best_constant"]


def test_the_shipped_seed_sources_each_carry_a_schedule_that_beats_their_constant():
    """The committed registry (`refit seed schedules` on models_store/seed): every source, not the groups'
    targets, has its schedule, pinned by the manifest, better than its own best constant (paired)."""
    manifest = verify_seed(DEFAULT_ROOT)
    sources = [a for a in manifest["agents"] if a["label"] != 5]
    assert len(sources) == 8 and all(SCHEDULE_FILE in a["files"] for a in sources)
    for a in sources:
        record = json.loads((DEFAULT_ROOT / a["dir"] / SCHEDULE_FILE).read_text())
        assert record["search"]["episodes"] == 960 and record["beats_best_constant"], a["name"]
        assert record["vs_best_constant"]["interval_90"][0] > 0
