"""References to artifacts held by the store."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class ArtifactRef(BaseModel):
    """A pointer to one immutable artifact: where it is and what its bytes hash to."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    key: str = Field(description="Store-relative key, e.g. 'artifacts/segment/ab/abcd....png'.")
    sha256: str = Field(description="Hex SHA-256 of the stored bytes.", min_length=64, max_length=64)
    media_type: str = Field(description="MIME type of the stored bytes, e.g. 'image/png'.")
    size: int = Field(ge=0, description="Size of the stored bytes.")
