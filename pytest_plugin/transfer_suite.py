"""The transfer suite (`--audit-transfer`): other models' saved counterexamples, replayed and re-scored by the model
under test. Opt-in: an exploit of another model is evidence about this one only when asked for.

`test_transfer_counterexample[<id>]` fails while another model's counterexample also fools this one;
`test_transfer_at_most_bound` is the verdict's `transfer` gate (how many of them fool it, of how many).
"""

from __future__ import annotations

import pytest

from pytest_plugin.session import check_gate, gate, session_of


def test_transfer_counterexample(audit_transfer_counterexample, audit_config, request) -> None:
    message = session_of(request.config).recheck_failure(audit_transfer_counterexample)
    with gate(audit_config):
        if message:
            pytest.fail(f"transfer: {message}", pytrace=False)


def test_transfer_at_most_bound(audit_config, request) -> None:
    check_gate(session_of(request.config).transfer_gate(), audit_config, request)
