"""Tools that train models for the backends (the inpainter's LoRA adapter), from the benchmark's renders.

They sit above the backends and the benchmark, which they both use; no backend imports them.
"""
