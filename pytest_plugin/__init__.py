"""pytest plugin for worldmodel-audit (kept outside the library package, as Hypothesis does)."""
