"""HDWDRL (paper section III): the learner, and the policy it leaves behind.

``config`` (every hyper-parameter, one dataclass), ``methods`` and ``errors`` (torch-free names
and errors for the CLI), ``observation`` (one builder for training and service), ``env`` (the
training environments), ``weighting`` (episode- and step-level weights, fusion), ``networks``
(the multi-head Q, the weighting nets, the agent), ``hdwdrl`` (the learner and training loop),
``policy`` (the trained agent flying in numpy), ``checkpoint`` (weights with their mission) and
``lookahead`` (rollouts over a policy at decision time). Imports :mod:`policies.planners` and
:mod:`sim_bridge.world`; only ``networks`` and ``hdwdrl`` import torch at module level.
"""
