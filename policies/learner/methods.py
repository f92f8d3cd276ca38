"""Names of the learned methods, importable without torch (the CLI lists them)."""

METHODS = ("hdwdrl", "hdwdrl-no-eac", "hdwdrl-no-sws", "static", "dynamic")

#: Reference planners a teacher is chosen from (``Config.teacher = "auto"``); random never teaches.
TEACHER_CANDIDATES = ("lawnmower", "greedy", "coverage", "comm")

#: Planners that need the mission to be built (``policies.registry.make_planner`` makes them),
#: flown by name like the reference planners but too slow to be one of ``compare``'s references.
MISSION_PLANNERS = ("lookahead",)
