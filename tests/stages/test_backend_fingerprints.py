"""Every registered backend's cache key follows its parameters: changing any field of its config
changes the digest its steps are stored under (``pipeline.steps.step_digest``: stage, backend,
``key_version()``, inputs, ``key_params()``), so a cached result never outlives a parameter
change. A field that on purpose stays out of the key (where, not what: a server's address, a
weights folder keyed by content, a retry budget) is listed below with its reason, and a listed
field that does enter the key fails as well, so the list stays true.
"""

from __future__ import annotations

import enum
from typing import Any, Literal, get_args, get_origin

import pytest
from pydantic import BaseModel, ValidationError

from scenecomplete.stages.registry import backend_config_class, backend_names
from scenecomplete.storage.keys import artifact_digest

_WEIGHTS_BY_CONTENT = "a weights folder: keyed by its content in key_version, not by where it lies"
_DEVICE = "where it runs, not what it computes (precision is its own field)"

NOT_IN_KEY: dict[tuple[str, str], dict[str, str]] = {
    ("enumerate", "vlm"): {
        "base_url": "where the server is",
        "api_key": "a credential (secret fields are never dumped)",
        "timeout_s": "how long to wait",
        "max_retries": "how often to retry",
        "backoff_s": "how long to wait between retries",
        "max_backoff_s": "how long to wait between retries",
        "cache_dir": "where answers are cached",
    },
    ("generate", "classical"): {"max_voxels": "refuses an object or lets it through unchanged"},
    ("generate", "hunyuan3d"): {"device": _DEVICE, "model_dir": _WEIGHTS_BY_CONTENT},
    ("generate", "instantmesh"): {
        "device": _DEVICE,
        "repo_dir": "where the code is cloned",
        "ckpt_dir": _WEIGHTS_BY_CONTENT,
        "zero123plus_dir": _WEIGHTS_BY_CONTENT,
        "dino_dir": _WEIGHTS_BY_CONTENT,
        "allow_pickle_checkpoints": "how files are read, not what they hold",
    },
    ("inpaint", "diffusion"): {
        "device": _DEVICE,
        "model_dir": _WEIGHTS_BY_CONTENT,
        "brushnet_dir": _WEIGHTS_BY_CONTENT,
        "lora_dir": _WEIGHTS_BY_CONTENT,
    },
    ("register", "foundationpose"): {"device": _DEVICE, "repo_dir": "where the code and weights are cloned"},
    ("scale", "dinov2"): {"device": _DEVICE, "dinov2_dir": _WEIGHTS_BY_CONTENT},
    ("segment", "grounded_sam2"): {"device": _DEVICE, "grounding_dino_dir": _WEIGHTS_BY_CONTENT, "sam2_dir": _WEIGHTS_BY_CONTENT},
}

# Fields whose other values the generic rules below cannot guess.
OTHER_VALUES: dict[str, list[Any]] = {
    "device": ["cpu"],
    "resolution": [256, 768],
    "max_image_side": [512],
    "families": [("auto",), ("extrusion", "auto")],
    "family_weights": [(1.0, 1.0, 1.0, 1.0, 1.0, 1.0)],
    "densities": [{"mug": 500.0}],
    "workspace_box": [(-0.5, 0.5, -0.5, 0.5, 0.2, 1.5)],
}

# An optional field left at None is tried with one value of each of its other types.
_ONE_OF = {str: "/tmp/other", int: 2, float: 0.01}

# Fields that have only one admissible value (nothing to change).
SINGLE_VALUED = {("register", "foundationpose", "dtype")}


def _backends() -> list[tuple[str, str]]:
    return [(stage, name) for stage, names in sorted(backend_names().items()) for name in names]


def _candidates(field: str, value: Any, annotation: Any) -> list[Any]:
    if field in OTHER_VALUES:
        return OTHER_VALUES[field]
    literal = [a for a in (annotation, *get_args(annotation)) if get_origin(a) is Literal]
    if literal:
        return [v for v in get_args(literal[0]) if v != value]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, enum.Enum):
        return [member for member in type(value) if member != value]
    if isinstance(value, int):
        return [value + 1, value - 1, 2 * value + 1]
    if isinstance(value, float):
        return [value * 1.5 + 0.01, value * 0.5, value + 0.1, value - 0.1]
    if isinstance(value, str):
        return [value + "-other", "other"]
    if value is None:
        return [_ONE_OF[a] for a in get_args(annotation) if a in _ONE_OF] + [
            "secret" for a in get_args(annotation) if getattr(a, "__name__", "") == "SecretStr"
        ]
    if isinstance(value, tuple) and value:
        return [(*_candidates(field, value[0], Any)[:1], *value[1:])]
    return []


def _leaves(model: BaseModel, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any, Any]]:
    """Every scalar field of ``model``, nested models' fields included, as (path, value, annotation)."""
    out = []
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out.extend(_leaves(value, (*prefix, name)))
        else:
            out.append(((*prefix, name), value, info.annotation))
    return out


def _with(document: dict[str, Any], path: tuple[str, ...], value: Any) -> dict[str, Any]:
    head, *rest = path
    return {**document, head: _with(document[head], tuple(rest), value) if rest else value}


def _digest(config: Any) -> str:
    return artifact_digest(
        stage=config.stage, backend=config.name, version=config.version, inputs=["input"], params=config.key_params()
    )


@pytest.mark.parametrize(("stage", "name"), _backends(), ids=lambda v: str(v))
def test_every_parameter_enters_the_backends_cache_key(stage, name):
    config_class = backend_config_class(stage, name)
    config = config_class()
    document = config.model_dump()
    exempt = NOT_IN_KEY.get((stage, name), {})
    base = _digest(config)
    unchanged, untried = [], []
    for path, value, annotation in _leaves(config):
        field = ".".join(path)
        if (stage, name, field) in SINGLE_VALUED:
            continue
        changed = None
        for candidate in _candidates(path[-1], value, annotation):
            try:
                changed = config_class.model_validate(_with(document, path, candidate))
                break
            except ValidationError:
                continue
        if changed is None:
            untried.append(field)
            continue
        keyed = _digest(changed) != base
        if keyed == (field in exempt):
            unchanged.append(f"{field}: {'in the key though listed as not' if keyed else 'changes no digest'}")
    assert not untried, f"{stage}.{name}: no other admissible value found for {untried} (add one to OTHER_VALUES)"
    assert not unchanged, f"{stage}.{name}: " + "; ".join(unchanged)


def test_the_backends_are_all_seen():
    # The classical profile's seven and the foundation backends at least.
    backends = _backends()
    assert len(backends) >= 14 and ("segment", "classical") in backends and ("generate", "instantmesh") in backends
