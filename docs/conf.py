"""Sphinx configuration: Markdown pages (MyST) and an API reference from ``__all__``."""

import filterpy_noisecov

project = "filterpy_noisecov"
author = "the filterpy_noisecov developers"
release = filterpy_noisecov.__version__
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "tutorials/*.py", "figures/*.py"]
html_theme = "alabaster"
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_ivar = True  # "Attributes" as field lists: no duplicate object descriptions
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections already describe every type
myst_heading_anchors = 3
# "ref.python": an "Attributes" field (napoleon's :ivar:) names an attribute, which Sphinx
# also tries as a link; a name that two classes share (filter_gain: CMStatistics and
# SteadyStateGain) is then ambiguous, though the field documents its own class.
suppress_warnings = ["myst.header", "ref.python"]
