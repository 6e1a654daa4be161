"""Presenting results: rendering clips and the HTML report."""
