"""The counterexample store: saved counterexamples and the one sealed entry format of every cache.

`corpus` is the namespace callers use: the record (`counterexample`, checked against `counterexample_schema`), its
files (`folders`), the starts a re-check reads (`starts`) and merging into an audit set (`merge`). `entries` is the
HMAC-sealed entry format of the attack, closed-loop and oracle caches. It sits below the λ search and planning,
which both write to it.
"""
