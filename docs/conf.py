"""Sphinx configuration: koopoc's user guide, design notes, measured figures and API reference.

``make docs`` builds it with warnings as errors (``sphinx-build -W --keep-going``).
"""
import importlib.metadata

project = "koopoc"
author = "koopoc developers"
copyright = "koopoc developers, MIT licence"
release = importlib.metadata.version("koopoc")
version = release

extensions = [
    "sphinx.ext.autodoc",
    "numpydoc",
]

# numpydoc renders Parameters, Returns, ... from the docstrings; the members are listed by autodoc's
# :members: in the API pages, so numpydoc's own member tables (which need autosummary stubs) are off
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
autodoc_member_order = "bysource"
autodoc_typehints = "none"          # the signature shows the names; the types are in the docstrings

exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path = []
