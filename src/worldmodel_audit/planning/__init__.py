"""Planning against the model: planners, the planner attack, its shrinking, closed-loop MPC, the oracle.

The oracle plans with the simulator itself as the scorer: the ceiling of what a planner reaches.
"""
