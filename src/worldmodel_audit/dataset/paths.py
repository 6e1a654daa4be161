"""Where sets live: a set folder's manifest, the shipped reference set's package folder, and what records call it."""

from __future__ import annotations

from pathlib import Path

MANIFEST = "manifest.json"
REFERENCE_SET = Path(__file__).parents[1] / "data" / "reference"
REFERENCE_NAME = "reference"  # what the command line and every record call the shipped set
