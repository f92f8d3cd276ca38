"""The planner protocol and the planners a planner engineer writes by hand.

``protocol`` (what a planner sees and returns; the stall guard), ``actions`` (the four moves
and the collision-free, priority-ordered choice), ``reference`` (random, greedy, lawnmower,
coverage, comm), ``rollout`` (batched episodes of any planner) and ``bound`` (lower bounds on
the completion time). Imports :mod:`sim_bridge.world` only: a planner never needs the learner.
"""
