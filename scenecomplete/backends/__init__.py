"""Stage backends, one subpackage per family (classical, foundation)."""
