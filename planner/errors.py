"""The service's one error kind, below every module that raises it (the slot loop, the launch)."""


class ServiceError(RuntimeError):
    """The service cannot fly this mission (e.g. another planner already does); one line."""
