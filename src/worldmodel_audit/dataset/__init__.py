"""Audit sets on disk: format, admission, build, verify, summaries."""
