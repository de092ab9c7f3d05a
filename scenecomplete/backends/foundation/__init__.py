"""The `foundation` profile: the paper's pretrained models (GPU; weights from a local directory)."""
