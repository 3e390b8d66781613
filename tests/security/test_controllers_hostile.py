"""Controllers whose declared network lies about their weights (issue 20, item 4).

`POST /controllers` with tiny weights and `metrics.network.hidden: [9000, 9000]` was stored (201),
and a worker then built two 9000x9000 networks from that number (349 MB -> 982 MB) before the weights
failed to load. Now the layout is read from the uploaded headers and checked against the bounds and
the declared network; the worker derives it again from the stored weights. Against one real
`refit serve` process (the package's `hostile_server`, loopback), and the worker's loader directly.
"""

from __future__ import annotations

import io
import json
import resource
import struct
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save

from api.helpers import GAINS, cuboid, store_files, weights
from app.registry.agent_layout import MAX_PARAMETERS, MAX_WIDTH, Layout, derive, read_header, reconcile
from app.registry.store import LocalArtefactStore

pytestmark = pytest.mark.services

REPO = Path(__file__).resolve().parents[2]
HUGE = {"network": {"hidden": [9000, 9000]}}


@pytest.fixture(scope="module")
def api(hostile_server):
    """A write client, an object to attach controllers to, and what the server has stored."""
    with hostile_server.client(hostile_server.admin_key, timeout=30) as c:
        obj = c.post("/api/v1/objects", json=cuboid()).json()

        def stored() -> tuple[list[int], list[str]]:
            ids = [x["id"] for x in c.get("/api/v1/controllers", params={"limit": 200}).json()["items"]]
            return ids, store_files(hostile_server.server.store_dir)

        yield c, obj["id"], stored


def _post(c, object_id: int, actor: bytes | None, critic: bytes | None, metrics: dict | None = None):
    data = {"object_id": str(object_id), "gains": json.dumps(GAINS), **({"metrics": json.dumps(metrics)} if metrics is not None else {})}
    files = {"actor": ("actor.safetensors", actor), "critic": ("critic.safetensors", critic)} if actor is not None else None
    return c.post("/api/v1/controllers", data=data, files=files)


def _fields(r) -> set[str]:
    assert r.status_code == 422, r.text
    return {e["field"] for e in r.json()["errors"]}


def test_a_declared_network_of_9000_units_is_422_and_nothing_is_stored(api):
    c, object_id, stored = api
    before = stored()
    tiny = weights(1, hidden=(4,)), weights(2, "critic", hidden=(4,))
    r = _post(c, object_id, *tiny, metrics=HUGE)
    assert _fields(r) == {"metrics.network.hidden"}
    assert "[9000, 9000]" in r.json()["detail"] and f"{MAX_WIDTH} units" in r.json()["detail"]
    # the tiny files that are no agent at all: every problem named, the declared one too
    junk = save({"w": np.ones((4, 3), np.float32)})
    assert _fields(_post(c, object_id, junk, junk, metrics=HUGE)) == {"metrics.network.hidden", "actor", "critic"}
    assert stored() == before


def test_a_consistent_upload_is_201_with_the_layout_of_its_weights(api):
    c, object_id, stored = api
    declared = {"obs_dim": 12, "act_dim": 6, "hidden": [8, 8], "activation": "tanh"}
    r = _post(c, object_id, weights(3, hidden=(8, 8)), weights(4, "critic", hidden=(8, 8)), metrics={"network": declared, "note": "x"})
    assert r.status_code == 201, r.text
    network = r.json()["metrics"]["network"]
    assert {k: network[k] for k in declared} == declared and r.json()["metrics"]["note"] == "x"
    assert network["actor"] == "obs 12 -> (8, 8) tanh -> 6 tanh"
    # nothing declared: the layout is read from the weights all the same
    r = _post(c, object_id, weights(5, hidden=(16,)), weights(6, "critic", hidden=(16,)))
    assert r.status_code == 201 and r.json()["metrics"]["network"]["hidden"] == [16]
    assert r.json()["id"] in stored()[0]


@pytest.mark.parametrize("case", ["mismatch", "activation", "unknown key", "no agent"])
def test_a_declared_network_must_agree_with_the_weights(api, case):
    c, object_id, stored = api
    before = stored()
    agent = weights(7, hidden=(4,)), weights(8, "critic", hidden=(4,))
    r, field = {
        "mismatch": lambda: (_post(c, object_id, *agent, metrics={"network": {"hidden": [32]}}), "metrics.network.hidden"),
        "activation": lambda: (_post(c, object_id, *agent, metrics={"network": {"activation": "gelu"}}), "metrics.network.activation"),
        "unknown key": lambda: (_post(c, object_id, *agent, metrics={"network": {"layers": 99}}), "metrics.network.layers"),
        "no agent": lambda: (c.post("/api/v1/controllers", json={"object_id": object_id, "gains": GAINS, "metrics": HUGE}), "metrics.network"),
    }[case]()
    assert _fields(r) == {field}
    assert stored() == before


def test_weights_outside_the_bounds_are_422(api):
    """Real tensors, within the upload limit, but wider, deeper or larger than an agent may be."""
    c, object_id, stored = api
    before = stored()
    for hidden, reason in (((MAX_WIDTH + 1,), "units"), ((4,) * 5, "hidden layers"), ((1024, 1024), "parameters")):
        r = _post(c, object_id, weights(9, hidden=hidden), weights(10, "critic", hidden=hidden))
        assert "actor" in _fields(r) <= {"actor", "critic"} and reason in r.json()["detail"], r.text
    # a header that claims 1 TB, and one shaped like an actor whose critic differs from it
    liar = struct.pack("<Q", 1 << 40) + b"{}"
    assert _fields(_post(c, object_id, liar, weights(11, "critic"))) == {"actor"}
    assert _fields(_post(c, object_id, weights(12, hidden=(4,)), weights(13, "critic", hidden=(8,)))) == {"critic"}
    assert stored() == before


def _source(network: dict | None, actor: bytes, critic: bytes, store: LocalArtefactStore):
    from app.control.etcl import Gains
    from app.pipeline.sources import SourceController
    from app.presets import preset

    return SourceController(id=1, name="stored before the check", assembly=preset("A", 1).assembly, gains=Gains.from_dict(GAINS),
                            actor_digest=store.put(io.BytesIO(actor)).digest, critic_digest=store.put(io.BytesIO(critic)).digest,
                            network=network)


def test_the_worker_never_sizes_a_network_from_the_record(tmp_path):
    """A row stored before the API checked (or edited in the database): the worker refuses it from
    the headers, before it builds a network, and its memory does not grow."""
    from app.pipeline.sources import PipelineInputError, load_agent_from_store

    store = LocalArtefactStore(tmp_path)
    tiny = weights(1, hidden=(4,)), weights(2, "critic", hidden=(4,))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(PipelineInputError, match=r"metrics.network.hidden: at most 4 hidden layers"):
        load_agent_from_store(store, _source(HUGE["network"], *tiny, store))
    with pytest.raises(PipelineInputError, match=r"metrics.network.hidden: \[8\] does not match"):
        load_agent_from_store(store, _source({"hidden": [8]}, *tiny, store))
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 50 * 1024  # KiB; two 9000x9000 nets are 650 MB
    agent = load_agent_from_store(store, _source(None, *tiny, store))
    assert agent.spec.hidden == (4,)


def test_every_seed_agent_validates():
    """The shipped seed registry (models_store/seed/) within the bounds, its records agreeing with its weights."""
    dirs = sorted(p.parent for p in (REPO / "models_store" / "seed").glob("*/*/agent.json"))
    assert len(dirs) == 10
    for d in dirs:
        with open(d / "actor.safetensors", "rb") as a, open(d / "critic.safetensors", "rb") as c:
            derived = derive(read_header(a), read_header(c))
        record = json.loads((d / "agent.json").read_text())["network"]
        assert reconcile(record, derived).as_dict() == record, d
        assert Layout(derived.hidden).parameters() <= MAX_PARAMETERS
