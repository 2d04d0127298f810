"""Pure helpers that both the agents and the critic use (and the nodes and the trainer).

``agents/`` and ``critic/`` never import each other, and ``protocol/`` is the wire, not
the maths, so the few helpers they share live here, once: the running normaliser and the
soft target update (``nn``), the decaying step size (``schedules``), the atomic checkpoint
file (``checkpoint``) and the episode and metric tallies (``tally``). Nothing here imports
another package of the project.
"""
