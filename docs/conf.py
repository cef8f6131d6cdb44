"""Sphinx configuration of the sb3_deco documentation.

Build: ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (warnings are errors).
The narrative pages are Markdown (MyST); the API reference is autodoc over the reST docstrings.
"""

import importlib
import os
import sys

from sphinx import addnodes

# The library and its test beds import from the repository root (no install needed to build the docs).
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

from sb3_deco.version import __version__  # noqa: E402

project = "sb3_deco"
author = "sb3_deco contributors"
copyright = "sb3_deco contributors"
release = __version__
version = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# MyST: ::: fences, definition lists, and anchors for "## headings" so pages can link to sections.
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# autodoc: document what a user calls; members in source order. As in SB3's reference, the signature on the class
# line (no separate ``__init__``, nor the ``__new__`` it drags in) and each parameter's type in its description.
autodoc_default_options = {
    "members": True,
    "member-order": "bysource",
    "show-inheritance": True,
}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
# Defaults as written (``th.optim.SGD``, not ``<class 'torch.optim.sgd.SGD'>``).
autodoc_preserve_defaults = True
autodoc_class_signature = "mixed"
autoclass_content = "class"
add_module_names = False
python_use_unqualified_type_names = True

html_theme = "furo"
html_title = f"sb3_deco {release}"
html_static_path = []
pygments_style = "sphinx"
pygments_dark_style = "monokai"


def _resolve_by_public_name(app, env, node, contnode):
    """Link a reference to a documented object by the trailing part of its name.

    The docstrings name classes by their module paths (``sb3_deco.common.team.team.DecoTeam``), while the reference
    documents the names a user imports (``sb3_deco.DecoTeam``). Where exactly one documented object ends with the
    same last one or two name components, the reference links there; otherwise it stays plain text.
    """
    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    parts = node.get("reftarget", "").split(".")
    for k in (2, 1):
        if len(parts) < k:
            continue
        tail = "." + ".".join(parts[-k:])
        # Canonical-path aliases of one object are not separate matches.
        matches = [n for n, entry in domain.objects.items() if ("." + n).endswith(tail) and not entry.aliased]
        if len(matches) == 1:
            found = domain.resolve_any_xref(env, node["refdoc"], app.builder, matches[0], node, contnode)
            return found[0][1] if found else None
    return None


def _real_module(module, fullname):
    """:return: the module that defines ``module.fullname`` (as viewcode finds it), or None"""
    try:
        obj = importlib.import_module(module)
        for part in fullname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError):
        return None
    return getattr(obj, "__module__", None)


def _viewcode_backlink_anchors(app, doctree, docname):
    """Give each documented object the anchor its source page's "[docs]" link points to.

    viewcode links back from a module's source page to ``<prefix>.<qualname>``, with one prefix per module: the
    path of the first object of that module it met. Objects of one module documented under other paths (the
    public ``sb3_deco.ConsensusManager`` beside ``sb3_deco.common.consensus.manager.metropolis_weights``) would get a
    link to an anchor that does not exist; this adds that anchor beside the object's own.
    """
    modules = getattr(app.env, "_viewcode_modules", {})
    for signature in doctree.findall(addnodes.desc_signature):
        module, fullname, ids = signature.get("module"), signature.get("fullname"), signature.get("ids")
        if not (module and fullname and ids):
            continue
        entry = modules.get(_real_module(module, fullname))
        if entry:
            alias = f"{entry[3]}.{fullname}"
            if alias not in ids:
                ids.append(alias)


def setup(app):
    app.connect("missing-reference", _resolve_by_public_name)
    app.connect("doctree-resolved", _viewcode_backlink_anchors)
