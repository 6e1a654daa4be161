"""The counterexample store: saved counterexamples and the one sealed entry format of every cache.

It sits below the λ search and planning, which both write to it.
"""
