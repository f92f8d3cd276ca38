"""Errors of the learning side, importable without pulling in torch (the CLI catches them)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here; the message is one line."""
