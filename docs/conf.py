"""Sphinx configuration: MyST Markdown pages, the furo theme, and the reference generated from the code at build time.

Built by `make docs` (`sphinx-build -W -n --keep-going`): every warning, broken cross-reference or internal link is
an error. Nothing is fetched: no intersphinx, no remote images; the build reads this checkout only.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
# This checkout's library and plugin, whatever is installed, and the local extension.
sys.path[:0] = [str(REPO / "src"), str(REPO), str(DOCS / "_ext")]

from worldmodel_audit.core.version import __version__  # noqa: E402

project = "worldmodel-audit"
author = "worldmodel-audit contributors"
copyright = "worldmodel-audit contributors"
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "wma_reference",
]
source_suffix = {".md": "markdown"}
smartquotes = False  # `--flag` stays two hyphens, not a dash
root_doc = "index"
exclude_patterns = ["_build", "CONTRIBUTING-docs.md", "**/.pytest_cache"]

myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_format = "short"
autodoc_default_options = {"members": True, "undoc-members": False}

html_theme = "furo"
html_title = f"worldmodel-audit {__version__}"
html_static_path: list[str] = []
