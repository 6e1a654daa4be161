"""A custom Hypothesis suite: no-release-stack branches of any length must score below the valid branch.

The strategy draws a test-split StackCube unit and λ (how many steps the gripper stays closed from the release);
each example is replayed in the simulator. Candidates that still succeed are not negatives: they are counted as
events (`--hypothesis-show-statistics`), not assumed away. Hypothesis shrinks a failure to the smallest λ.

    .venv/bin/pytest example_suites/test_search_release.py --world-model=SPEC --hypothesis-show-statistics
"""

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from worldmodel_audit import search
from worldmodel_audit.search import strategies as wst


@settings(max_examples=6, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_no_release_is_never_preferred(data, audit_set, world_model):
    iv = data.draw(wst.interventions(audit_set, "no-release-stack", split="test"), label="intervention")
    ev = search.evaluate(world_model, iv)
    event(ev.outcome)
    assert not ev.false_success, search.describe(ev)
