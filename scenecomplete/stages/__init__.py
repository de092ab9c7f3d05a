"""The six stages of the SceneComplete method plus selection: contracts, registry, profiles."""

from scenecomplete.stages.registry import BackendConfig, backend_names, load_backend_config

__all__ = ["BackendConfig", "backend_names", "load_backend_config"]
