"""The multipart forms of `POST /objects` (a CAD file and its import options) and `POST /controllers`
(gains and an agent), described from the pydantic models that validate them, so that the OpenAPI
document says what the server refuses and no hand-written copy drifts from the JSON rules
(schemathesis checks both directions in tests/api/test_schemathesis.py)."""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from app.cad import UNITS_MM
from app.control.geometry import AssemblyObject

# [0-9] and a space, not \d and \s: JSON Schema's and the server's regex engines agree on those
_NUMBER = r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?"
#: What `app.cad.mesh.parse_axis` reads: a named axis, auto, or three numbers (whose direction must not be zero).
AXIS_PATTERN = rf"^(?:[xyzXYZ]|auto| *{_NUMBER} *, *{_NUMBER} *, *{_NUMBER} *)$"
_ASSEMBLY = AssemblyObject.model_fields


class CadImportForm(BaseModel):
    """The text fields beside the CAD `file`: `refit geometry import`'s options, with the JSON contract's
    rules for the values that end up in the object (an empty field is refused like any other bad value)."""

    model_config = ConfigDict(extra="forbid")
    name: Annotated[str, *_ASSEMBLY["name"].metadata] | None = Field(None, description="Default: the file's stem.")
    clearance_mm: Annotated[float, *_ASSEMBLY["clearance_mm"].metadata] | None = Field(
        None, description="Radial clearance in mm (default 0.1).")
    depth_mm: Annotated[float, *_ASSEMBLY["depth_mm"].metadata] | None = Field(
        None, description="Hole depth L in mm: required for DXF; overrides a mesh's length.")
    axis: str | None = Field(None, json_schema_extra={"pattern": AXIS_PATTERN},
                             description="Insertion axis of a mesh: x, y, z, auto or 'ax,ay,az' (default: found); not for DXF.")
    units: Literal[tuple(UNITS_MM)] | None = Field(  # type: ignore[valid-type]
        None, description="Units of the file's coordinates (default mm; DXF: from $INSUNITS).")

    @field_validator("axis")
    @classmethod
    def _axis(cls, v: str | None) -> str | None:
        # the schema's pattern, with a reason a user reads instead of the pattern itself
        if v is not None and not re.fullmatch(AXIS_PATTERN, v):
            raise ValueError(f"{v!r} is not x, y, z, auto or three numbers 'ax,ay,az'")
        return v


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    """`node` with each `#/$defs/...` reference replaced by its definition: a part's schema sits inside
    the operation, where the model's own `$defs` do not exist."""
    if isinstance(node, dict):
        ref = node.get("$ref", "")
        if ref.startswith("#/$defs/"):
            return _inline(defs[ref.removeprefix("#/$defs/")], defs)
        return {k: _inline(v, defs) for k, v in node.items()}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


def _part(schema: dict[str, Any]) -> dict[str, Any]:
    """A form field's schema: a form part is never null (leaving it out is how it is not given)."""
    variants = schema.get("anyOf", [])
    if variants and {"type": "null"} in variants:
        rest = [v for v in variants if v != {"type": "null"}]
        schema = {**{k: v for k, v in schema.items() if k != "anyOf"}, **(rest[0] if len(rest) == 1 else {"anyOf": rest})}
    return {k: v for k, v in schema.items() if k != "title" and not (k == "default" and v is None)}


def form_schema(model: type[BaseModel], files: dict[str, str], required_files: tuple[str, ...] = ()) -> dict[str, Any]:
    """The multipart/form-data schema of `model`'s fields plus the file parts `files` (name: description).
    An object-valued field (gains, metrics) is a JSON part, as OpenAPI encodes objects in multipart."""
    schema = model.model_json_schema()
    defs = schema.get("$defs", {})
    properties = {name: _part(_inline(prop, defs)) for name, prop in schema["properties"].items()}
    properties.update({name: {"type": "string", "format": "binary", "description": text} for name, text in files.items()})
    return {"type": "object", "additionalProperties": False, "required": [*schema.get("required", []), *required_files],
            "properties": properties}


def form_body(json_ref: str, multipart: dict[str, Any], encoding: dict[str, Any]) -> dict[str, Any]:
    """`openapi_extra` for a route that reads JSON (the model at `json_ref`) or the multipart form."""
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": json_ref}},
        "multipart/form-data": {"schema": multipart, "encoding": encoding},
    }}}
