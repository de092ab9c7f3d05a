"""The `classical` profile: CPU, no downloaded weights; geometry and image processing."""
