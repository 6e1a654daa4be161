"""worldmodel-audit: property tests for planner-facing world models at the local action boundary."""

__version__ = "0.1.0"

# Schema of the on-disk audit set; bump when the layout or the hashed fields change.
AUDIT_SET_SCHEMA = 1
