"""Bridges between the domain packages, which know nothing of one another.

``rankings`` (belief <-> robotaxi: a ranking's reward table and agent), ``timelines``
(robotaxi -> reaction: an episode's event timeline at the studies' pace), ``stage1`` (robotaxi
+ reaction: simulated stage-1 datasets), ``gym_rewards`` (belief -> the Gymnasium wrapper's
reward) and ``evaluation`` (reaction + belief: holdout Kendall tau, calibration, priors). A
second domain mirrors these modules. A bridge may import the domain packages and the shared
plumbing at ``app/`` top level, and other bridges; never a command, ``app.live`` or
``app.study``.
"""
