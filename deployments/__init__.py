"""deployments layer (see DESIGN.md)."""
