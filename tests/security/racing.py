"""Two racing uploads of one new agent, many rounds (issue 31, item 1): what tests/security/test_store_race.py
and `python -m benchmarks store_race` both run against a real `refit serve`.

Each round uploads the same new agent (actor and critic) twice at once, from two threads released by one
barrier: one request names a stored object (201), the other an object that does not exist, so it fails
late, after its files were written (422 before step 19, 404 since). Afterwards every committed controller's actor and critic is
downloaded and the ones that do not answer 200 are counted as lost. Only loopback; the rounds are bounded.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import httpx

from api.helpers import GAINS, weights

#: An object id no test database reaches: the failing request's refusal comes after its files were written.
MISSING_OBJECT_ID = 987_654_321
#: How the server refuses a missing object: 422 before step 19, 404 since (issue 31, item 10).
MISSING_OBJECT_STATUSES = (404, 422)


@dataclass(frozen=True)
class RaceFigures:
    """What one run of `race` saw."""

    rounds: int
    committed: int
    """Good uploads answered 201."""
    refused: int
    """Uploads naming the missing object refused (404, or 422 before step 19)."""
    agent_files: int
    """Actor and critic files the committed controllers reference (2 per controller)."""
    lost: int
    """Of those, the ones whose download did not answer 200."""
    other_answers: list[int]
    """Statuses that were neither of the two expected ones (should stay empty)."""
    controller_ids: list[int]
    """The committed controllers."""


def upload(client: httpx.Client, object_id: int, actor: bytes, critic: bytes) -> httpx.Response:
    return client.post("/api/v1/controllers", data={"object_id": str(object_id), "gains": json.dumps(GAINS)},
                       files={"actor": ("actor.safetensors", actor), "critic": ("critic.safetensors", critic)})


def race(base_url: str, key: str, object_id: int, rounds: int, seed: int = 0) -> RaceFigures:
    """`rounds` rounds of the two racing uploads against the server at `base_url`, then every committed
    controller's actor and critic downloaded. `seed` makes each call's agents new to the store."""
    headers = {"X-API-Key": key}
    answers: dict[str, list[httpx.Response]] = {"good": [], "bad": []}
    with httpx.Client(base_url=base_url, headers=headers, timeout=60) as good, \
            httpx.Client(base_url=base_url, headers=headers, timeout=60) as bad:
        for i in range(rounds):
            actor, critic = weights(seed + 2 * i, hidden=(16,)), weights(seed + 2 * i + 1, "critic", hidden=(16,))
            barrier = threading.Barrier(2)

            def send(name: str, client: httpx.Client, target: int) -> None:
                barrier.wait(10)
                answers[name].append(upload(client, target, actor, critic))

            threads = [threading.Thread(target=send, args=("good", good, object_id)),
                       threading.Thread(target=send, args=("bad", bad, MISSING_OBJECT_ID))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(120)
        committed = [r.json()["id"] for r in answers["good"] if r.status_code == 201]
        lost = sum(good.get(f"/api/v1/controllers/{cid}/agent", params={"part": part}).status_code != 200
                   for cid in committed for part in ("actor", "critic"))
    other = sorted(r.status_code for r in answers["good"] if r.status_code != 201) + \
        sorted(r.status_code for r in answers["bad"] if r.status_code not in MISSING_OBJECT_STATUSES)
    refused = sum(r.status_code in MISSING_OBJECT_STATUSES for r in answers["bad"])
    return RaceFigures(rounds, len(committed), refused, 2 * len(committed), lost, other, committed)
