"""Sphinx configuration of the sb3_mattar documentation (``sphinx-build -W docs docs/_build/html``)."""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

import sb3_mattar  # noqa: E402

project = "sb3_mattar"
author = "sb3_mattar contributors"
copyright = "2026, sb3_mattar contributors"
version = release = sb3_mattar.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
master_doc = "index"
exclude_patterns = ["_build", "case_study/seeds", "results/*/report.md", "results/*/finetune_report.md"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
# the optional extras (rl-zoo, JAX) are not needed to document the package
autodoc_mock_imports = ["jax", "jaxmarl", "ray"]

html_theme = "sphinx_rtd_theme"
html_title = f"sb3_mattar {release}"
html_static_path: list[str] = []
