"""Names of the learned methods, importable without torch (the CLI lists them)."""

METHODS = ("hdwdrl", "hdwdrl-no-eac", "hdwdrl-no-sws", "static", "dynamic")

#: Reference planners a teacher is chosen from (``Config.teacher = "auto"``); random never teaches.
TEACHER_CANDIDATES = ("lawnmower", "greedy", "coverage", "comm")
