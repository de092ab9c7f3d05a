"""Ingest: a frame enters the store by content, cleaned once, before any stage reads it."""

from __future__ import annotations

from typing import Any

import numpy as np

from scenecomplete.errors import InputError
from scenecomplete.geometry.depth_filter import DEPTH_FILTER_VERSION, filter_depth
from scenecomplete.model import FrameRef, Provenance, RGBDFrame
from scenecomplete.pipeline.config import IngestConfig
from scenecomplete.storage import ArtifactStore, artifact_digest, artifact_key, sha256_bytes
from scenecomplete.storage.codecs import encode_npy, encode_png


def ingest_frame(store: ArtifactStore, frame: RGBDFrame, ingest: IngestConfig) -> FrameRef:
    """Copy a frame into the store by content (RGB as PNG, depth as float32 metres NPY).

    With ``ingest.filter_depth`` the depth every stage reads is the filtered one, stored under a
    key derived from the raw depth's hash, the filter's version and its parameters; the raw
    depth is kept beside it and the filter is recorded in the reference, so the manifest says
    what was done, and a change to the filter changes every downstream key and nothing else.
    """
    rgb_bytes = encode_png(np.asarray(frame.rgb))
    raw = np.asarray(frame.depth, dtype=np.float32)
    raw_bytes = encode_npy(raw)
    rgb = store.put_content(f"inputs/{sha256_bytes(rgb_bytes)}.png", rgb_bytes, "image/png")
    raw_ref = store.put_content(f"inputs/{sha256_bytes(raw_bytes)}.npy", raw_bytes, "application/x-npy")
    common: dict[str, Any] = {"scene_id": frame.scene_id, "rgb": rgb, "intrinsics": frame.intrinsics, "source": frame.source}
    if not ingest.filter_depth:
        return FrameRef(depth=raw_ref, **common)
    params = ingest.depth_filter.model_dump(mode="json")
    provenance = Provenance(
        stage="ingest", backend="depth_filter", version=DEPTH_FILTER_VERSION, params=params, inputs=(raw_ref.sha256,)
    )
    digest = artifact_digest(
        stage="ingest", backend="depth_filter", version=DEPTH_FILTER_VERSION, inputs=[raw_ref.sha256], params=params
    )
    filtered, _ = filter_depth(raw, frame.intrinsics.fx, ingest.depth_filter)
    if not (filtered > 0).any():
        raise InputError(frame.source or frame.scene_id, "the ingest depth filter removed every depth measurement")
    depth_bytes = encode_npy(filtered)
    depth_key = artifact_key("ingest", "depth_filter", digest, "depth.npy")
    depth = store.put_content(depth_key, depth_bytes, "application/x-npy")
    store.remove_stale_partials(depth_key.rsplit("/", 1)[0])  # where an ingest that was killed left its own
    return FrameRef(depth=depth, raw_depth=raw_ref, ingest=provenance, **common)
