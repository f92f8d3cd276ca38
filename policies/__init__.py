"""Planners, the HDWDRL learner, and the experiments that compare them: three packages and a registry.

* :mod:`policies.planners`: the planner protocol every planner implements, the legal-move
  contract, the hand-written reference planners, batched rollouts and the lower bounds on T.
  Imports only :mod:`sim_bridge.world`.
* :mod:`policies.learner`: HDWDRL (paper section III). Hyper-parameters, the observation, the
  weighting, the networks, the learner, checkpoints, the numpy policy that flies, and the
  look-ahead over it. Imports the planners (a teacher, a rollout).
* :mod:`policies.experiments`: the paper's comparison, sweeps, rollout policy iteration and the
  exact coverage optimum; where many runs go. Imports the two above.

:mod:`policies.registry` turns a name or a checkpoint into a planner, the one module that
knows every planner. Nothing here imports ``planner`` (tests/test_architecture.py).
"""
