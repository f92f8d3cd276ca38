"""The fleet's airspace: the separation rules, and the two sequences that must obey them.

``rules`` (where in a cell each aircraft waits, at which height; queues, launch and return
layers), ``launch`` (take-off, climb and the first targets) and ``homecoming`` (return,
descent and landing, one layer at a time). The service's slot loop calls them; they call
back only into the service's MAVLink links and state.
"""
