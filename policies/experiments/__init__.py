"""Experiments over planners and learners: what the docs' tables and figures come from.

``runs`` (where many runs go: Ray or a process pool), ``compare`` (the paper's Fig. 2),
``sweep`` (missions x methods x seeds x settings from one file), ``improve`` (rollout policy
iteration of a trained policy) and ``optimum`` (the exact coverage optimum by CP-SAT). Imports
the learner and the planners; nothing imports it but the CLI.
"""
