"""The six stages of the SceneComplete method plus selection: contracts, registry, profiles."""

from scenecomplete.stages.registry import STAGES, BackendConfig, available_backends, backend_names, load_backend_config

__all__ = ["STAGES", "BackendConfig", "available_backends", "backend_names", "load_backend_config"]
