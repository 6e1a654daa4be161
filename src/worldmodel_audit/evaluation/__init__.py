"""Metrics (pure numpy), the audit, assertion helpers and the paper's reproduction."""
