"""The checks between a policy's commanded targets and the arms (``action_safety``).

It sits above ``force`` and ``sim`` (the iiwa 7 model, its joint speed limits) and below the
simulated rollouts and the robot side, which both filter their targets through it.
"""
