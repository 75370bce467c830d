"""Reconstruction methods: one module per method, each a dataclass config plus a torch model."""
