"""Entry point reserved for the `pytest --world-model=SPEC` audit plugin.

It registers no hooks yet and imports nothing heavy, so installing worldmodel-audit never changes or
slows an unrelated pytest run.
"""
