"""Request and response bodies of the REST API (pydantic); the OpenAPI document is built from these."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, StrictBool, create_model, field_validator

from app.api.json_bounds import MAX_FREE_JSON_BYTES, MAX_FREE_JSON_DEPTH, MAX_FREE_JSON_ELEMENTS, free_json_problem
from app.control.geometry import AssemblyObject
from app.registry.agent_layout import ACTIVATIONS, MAX_HIDDEN_LAYERS, MAX_PARAMETERS, MAX_WIDTH

T = TypeVar("T")
#: Ids are 32-bit on every backend (PostgreSQL INTEGER); larger numbers are refused as 422, not sent to the database.
MAX_ID = 2**31 - 1
DbId = Annotated[int, Field(ge=1, le=MAX_ID)]
#: A gain: any positive finite number. ETCL's gain is a constant over the plant gain, which goes to zero
#: with the part's size (alpha of a 0.2 mm radius, 0.5 mm deep cylinder is about 3.4e5 rad/(N m)), so no
#: upper bound is physical; one here made the API refuse to list what its own pipeline had stored.
Positive = Field(gt=0, allow_inf_nan=False)
#: What a gain may be where it enters (POST /controllers), in m/N or rad/(N m): wide enough for any
#: physical part (the presets and the seed registry span 2.2e-7 to 4.4; the 0.2 mm cylinder above is
#: 3.4e5), narrow enough that ETCL's products and ratios stay finite (1e308 was stored, then every
#: job that used it failed on a non-finite number). Answers keep `Positive`: the pipeline's own
#: results are listed whatever they are.
MIN_GAIN, MAX_GAIN = 1e-12, 1e12
GainInput = Field(ge=MIN_GAIN, le=MAX_GAIN, allow_inf_nan=False)
#: A name or label: no control characters (PostgreSQL text cannot hold NUL; the geometry's `name` has the same rule).
ShortText = Annotated[str, Field(max_length=200, pattern=r"^[^\x00-\x1f]*$")]



class Page(BaseModel, Generic[T]):
    """One page of a list, in ascending id order; pass `next_cursor` as `cursor` for the next one."""

    items: list[T]
    next_cursor: str | None = Field(description="Null on the last page.")


class Features(BaseModel):
    """Geometric features of an object (as `refit geometry show --json`)."""

    name: str
    R_hat_mm: float = Field(description="Largest distance from the outline to the area centroid.")
    area_mm2: float
    centroid_mm: list[float] = Field(description="Centroid in the frame the section was given in.")
    depth_mm: float
    shape_scale: dict[str, float] = Field(description="Dimensionless shape scales s_x, s_y, s_z, s_alpha, s_beta.")
    plant_gain: dict[str, float] = Field(description="Contact stiffness per component: N/m (x, y, z), N m/rad (alpha, beta).")


class ObjectOut(BaseModel):
    id: int
    name: str
    geometry: AssemblyObject
    features: Features
    cad_import: dict[str, Any] | None = Field(
        None, description="For an object read from a CAD file: the import report (format, file, axis, extent, kind, ...); else null."
    )
    created_at: dt.datetime


class GainsModel(BaseModel):
    """Compliance gains K: m/N for x, y, z; rad/(N m) for alpha, beta, gamma."""

    model_config = ConfigDict(
        extra="forbid",
        title="Gains",
        json_schema_extra={"examples": [{"x": 3.39e-5, "y": 3.39e-5, "z": 5.0e-5, "alpha": 1.2e-2, "beta": 1.2e-2, "gamma": 8.0e-3}]},
    )
    x: float = Positive
    y: float = Positive
    z: float = Positive
    alpha: float = Positive
    beta: float = Positive
    gamma: float = Positive


#: `GainsModel` as a client sends it (POST /controllers): each gain within [MIN_GAIN, MAX_GAIN].
GainsInput = create_model("GainsInput", __base__=GainsModel, __doc__=f"Compliance gains K, each in [{MIN_GAIN:g}, "
                          f"{MAX_GAIN:g}]: m/N for x, y, z; rad/(N m) for alpha, beta, gamma.",
                          **{name: (float, GainInput) for name in GainsModel.model_fields})


class ControllerCreate(BaseModel):
    """A source controller: gains for a stored object. As multipart, `gains` and `metrics` are JSON text
    fields and `actor`/`critic` are safetensors files (both or neither)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"object_id": 1, "name": "cuboid-A1 tuned", "gains": GainsModel.model_config["json_schema_extra"]["examples"][0], "metrics": {}}]  # type: ignore[index]
        },
    )
    object_id: DbId
    name: ShortText = ""
    gains: GainsInput  # type: ignore[valid-type]
    metrics: dict[str, Any] = Field(default_factory=dict, description=(
        f"Free-form evaluation figures (at most {MAX_FREE_JSON_BYTES:,} bytes as compact JSON, "
        f"{MAX_FREE_JSON_ELEMENTS:,} elements, {MAX_FREE_JSON_DEPTH} levels; lists of controllers carry them "
        "only with include=metrics), except `network`: the agent's layout is read from the uploaded weights "
        f"(at most {MAX_HIDDEN_LAYERS} hidden layers of at most {MAX_WIDTH} units, {MAX_PARAMETERS:,} parameters in "
        f"actor and critic) and stored here; a declared `network` (obs_dim, act_dim, hidden, activation: "
        f"{', '.join(ACTIVATIONS)}) must agree with the weights, and a controller without an agent has none."))

    @field_validator("metrics")
    @classmethod
    def _bounded(cls, v: dict[str, Any]) -> dict[str, Any]:
        if (reason := free_json_problem(v)) is not None:
            raise ValueError(reason)
        return v


class ArtefactRef(BaseModel):
    digest: str = Field(description="sha256, lower-case hex.")
    size_bytes: int


class AgentOut(BaseModel):
    actor: ArtefactRef
    critic: ArtefactRef


class ControllerOut(BaseModel):
    id: int
    object_id: int
    kind: Literal["source", "reconfigured"]
    name: str
    gains: GainsModel
    metrics: dict[str, Any]
    agent: AgentOut | None = Field(description="The trained DDPG agent, if one was uploaded or trained.")
    bundle_digest: str | None
    parent_job_id: int | None = Field(description="The job that produced it (reconfigured controllers).")
    source_controller_ids: list[int] = Field(description="Lineage: the source controllers it was transferred from.")
    created_at: dt.datetime


class ControllerListItem(ControllerOut):
    """A controller in a list: its free-form `metrics` only when asked for (`include=metrics`), so that a
    page's size does not grow with what clients stored there."""

    metrics: dict[str, Any] | None = Field(  # type: ignore[assignment]
        None, description="Null unless the list was asked for include=metrics; GET /controllers/{id} always has it.")


class EtclReference(BaseModel):
    controller_id: int
    object_id: int
    reference: str = Field(description="The reference object's name.")
    constant: dict[str, float]
    gains: dict[str, float]


class EtclOut(BaseModel):
    """ETCL gains for the object, from the reference controllers' objects and gains."""

    object_id: int
    law: Literal["theorem", "paper"]
    gains: GainsModel
    per_reference: list[EtclReference]
    spread: dict[str, float] = Field(description="(max - min) / mean of the references' predictions.")


#: Most sources one job may name (each is a teacher: its similarity part, its agent in memory), and the
#: most its default takes.
MAX_SOURCES = 64


class ReconfigurationCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"target_object_id": 5, "source_controller_ids": [1, 2], "method": "wdpd", "episodes": 200, "seed": 0}]},
    )
    target_object_id: DbId
    source_controller_ids: list[DbId] | None = Field(
        None, min_length=1, max_length=MAX_SOURCES, description=f"At most {MAX_SOURCES}. Default: the registry's "
        f"source controllers nearest the target's geometry, at most {MAX_SOURCES} (all of them when there are no "
        "more): nearest by ETCL's extrapolation, the sum over x, y, z, alpha, beta of |log(plant gain of the "
        "source's object / plant gain of the target)|, ties by id; sources whose stored gains give no finite "
        "ETCL prediction for this target are left out. The job's params list the ids chosen, in id order.",
    )
    method: Literal["wdpd", "equal", "most", "least", "direct", "schedule"] = Field(
        "wdpd",
        description="wdpd: weighted dimensional policy distillation (the paper's method); the baselines of the "
        "paper's Fig. 8: equal weights, only the most / least similar source, direct training (no transfer); "
        "schedule: the gain-schedule search alone (no similarity, no policy: the fastest job).",
    )
    law: Literal["theorem", "paper"] = Field("theorem", description="The ETCL law for the gains.")
    episodes: int = Field(200, ge=1, le=100_000)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    eval_starts: int = Field(100, ge=1, le=1000, description="Seeded starts of the final evaluation in simulation.")
    similarity_samples: int = Field(
        16, ge=1, le=256, description="Start states (in contact) of Algorithm 1 per source: its cost grows linearly "
        "with them, its bootstrap intervals narrow as 1/sqrt of them.")
    schedule_episodes: int | None = Field(
        None, ge=0, le=20_000, description="Episodes of the gain-schedule search (CMA-ES) that runs beside the "
        "learner (step 14); 0: no search (the paper's stages alone). Default: 960 from the best constant, 240 "
        "when the search starts from the sources' schedules (step 15). The constant scan's 144 episodes come on top.")
    schedule_start: Literal["auto", "sources", "cold"] = Field(
        "auto", description="Where the schedule search starts. auto: from the mixture of the sources' own "
        "schedules (weighted by Algorithm 1's W when the method runs it, else equally) where sources carry one "
        "that beats their best constant, else from the best constant; sources: from every source's schedule, "
        "beaten or not; cold: from the best constant.")
    source_reading: Literal["similarity", "transfer"] | None = Field(
        None, description="How the sources' schedules start the search. similarity: their mixture weighted by "
        "Algorithm 1's W (the paper's reading); transfer: each source's schedule tried on the constant scan's "
        "starts and the best one alone (similarity as predicted zero-shot transfer, 64 more episodes for 4 "
        "sources). Default: transfer, which step 15's transfer measure found better by a rule fixed before the "
        "run (docs/results.md).")
    scan_starts: int = Field(
        16, ge=1, le=256, description="Seeded starts per scale of the constant scan (x1/8 to x2 of the ETCL gains), "
        "which picks the best constant and measures the stable limit that bounds the schedule.")
    # strict: the schema says boolean, and pydantic's lax mode took 0 and "yes" as one (schemathesis found it)
    with_direct_baseline: StrictBool = Field(
        False, description="Also train directly on the target with the same budget, for the learning-curve comparison."
    )


class JobOut(BaseModel):
    id: int
    kind: Literal["reconfigure", "train"]
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    stage: str | None
    progress: float = Field(ge=0, le=1)
    message: str | None
    error: str | None
    target_object_id: int | None
    params: dict[str, Any]
    result: dict[str, Any] | None = Field(description="Filled by the pipeline; holds `controller_id` once succeeded.")
    attempts: int
    cancel_requested: bool
    heartbeat_at: dt.datetime | None
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scope: Literal["read", "write", "admin"]
    label: ShortText = ""
    expires_at: AwareDatetime | None = Field(
        None, description="After this instant (ISO 8601 with a time zone, in the future) the key answers 401; "
        "null: never."
    )

    @field_validator("expires_at")
    @classmethod
    def _in_the_future(cls, v: dt.datetime | None) -> dt.datetime | None:
        if v is not None and v <= dt.datetime.now(dt.timezone.utc):
            raise ValueError("must be in the future")
        return v


class KeyOut(BaseModel):
    id: int
    prefix: str = Field(description="Random, not secret: tells keys apart (a generated key starts with it).")
    scope: Literal["read", "write", "admin"]
    label: str
    created_at: dt.datetime
    expires_at: dt.datetime | None = Field(description="When the key stops working; null: never.")
    revoked: bool


class KeyCreated(KeyOut):
    key: str = Field(description="The key itself; shown only in this response.")


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    database: Literal["ok", "fail"]
    store: Literal["ok", "fail"]
    details: dict[str, str] | None = Field(None, description="Why a component failed; only with a valid X-API-Key.")


class WorkerOut(BaseModel):
    identity: str = Field(description="host:pid:nonce; the same text is a job's lease owner while it runs there.")
    name: str = Field(description="Celery node name.")
    hostname: str
    pid: int
    job_id: int | None = Field(description="The job it works on now, if any.")
    started_at: dt.datetime
    last_seen_at: dt.datetime
    seen_s_ago: float
    alive: bool = Field(description="Seen within `stale_after_s`.")


class Workers(BaseModel):
    alive: int = Field(description="How many workers are alive: with none, queued jobs wait.")
    stale_after_s: float
    items: list[WorkerOut]
