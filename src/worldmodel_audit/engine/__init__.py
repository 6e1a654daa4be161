"""The data engine: where the planners go, labelled by the simulator, and models trained on it.

`labeling` labels fresh starts, `mining` is the planner-adversarial training loop, `dagger` runs the
engine in rounds.
"""
