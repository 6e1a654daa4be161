"""Where sets live: a set folder's manifest, the shipped reference set's package folder, and what records call it."""

from __future__ import annotations

from pathlib import Path

MANIFEST = "manifest.json"
REFERENCE_SET = Path(__file__).parents[1] / "data" / "reference"
REFERENCE_NAME = "reference"  # what the command line and every record call the shipped set
# The shipped set's content hash (over its manifest and every episode entry; tests/test_reference_set.py keeps it
# current): a set with this hash holds the shipped entries, which passed the schema checks when it was built.
REFERENCE_CONTENT_HASH = "19dd35d7688b3a116740b3faff501264a13baabb83d3928e6f7df9cd9f962d98"
