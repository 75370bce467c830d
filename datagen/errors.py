"""The render pipeline's expected failure, raised by every part of it (planning, manifest,
workers, the coordinator) and shown by the CLI as one line (exit status 1)."""


class PipelineError(Exception):
    """An expected failure with a one-line message naming what is wrong (the CLI exits with 1)."""
