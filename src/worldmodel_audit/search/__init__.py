"""The λ search for simulator-verified false successes: interventions, outcomes, strategies, the search, boundaries.

One intervention replayed and scored is an `outcome` (`Evaluation`: what the pair says about the model); Hypothesis
`strategies` draw λ, `operator_search` runs the search, `boundary` bisects toward the smallest λ that still fools
the model, and `saved` re-checks a saved counterexample by the same rule. Planning against the model is `planning`'s,
the counterexample store `store`'s.

`from worldmodel_audit import search` gives the search API in one namespace (`search.search`, `search.evaluate`,
`search.describe`, `search.recheck`, ...); the library's own modules import the submodules directly.
"""

from worldmodel_audit.search.boundary import Boundary, bisect_boundary, ray_point
from worldmodel_audit.search.intervention import Intervention, applicable_units, unit_plan
from worldmodel_audit.search.operator_search import (
    FalseSuccess,
    SearchConfig,
    SearchResult,
    random_search,
    run_job,
    search,
)
from worldmodel_audit.search.outcome import (
    BUDGET_SPENT,
    FALSE_SUCCESS,
    REJECTED,
    UNVERIFIED,
    VACUOUS,
    Evaluation,
    Evaluator,
    describe,
    evaluate,
    violation,
)
from worldmodel_audit.search.saved import Recheck, intervention_of, recheck
from worldmodel_audit.sim.replay import SimulatorReplay, Starts, replay_for

__all__ = ["BUDGET_SPENT", "FALSE_SUCCESS", "REJECTED", "UNVERIFIED", "VACUOUS", "Boundary", "Evaluation",
           "Evaluator", "FalseSuccess", "Intervention", "Recheck", "SearchConfig", "SearchResult", "SimulatorReplay",
           "Starts", "applicable_units", "bisect_boundary", "describe", "evaluate", "intervention_of", "random_search",
           "ray_point", "recheck", "replay_for", "run_job", "search", "unit_plan", "violation"]
