"""Render the package's reStructuredText docstring markup in the MkDocs API reference.

The docstrings follow numpydoc and use Sphinx's cross-reference roles (``:class:`x```,
``:func:``, ``:meth:``, ``:attr:``, ``:mod:``, ``:data:``, ``:exc:``, ``:obj:``) and math
(``:math:`x``` and ``.. math::`` blocks), which mkdocstrings does not understand. This griffe
extension (listed under ``extensions`` in ``mkdocs.yml``) rewrites them, before the
docstrings are parsed, into what the MkDocs toolchain renders:

- a role becomes an *optional* autorefs cross-reference, ``<autoref identifier="path"
  optional><code>title</code></autoref>``: a link where the target is documented on the site,
  the name in code font where it is not (``pandas.DataFrame``), and never a warning. Names are
  resolved as Python would in the docstring's scope (``:meth:`summary``` in a method of
  ``CycleSolution`` links ``ocbounce.results.solution.CycleSolution.summary``); ``~`` shows the last
  component only, ``title <target>`` a title of its own;
- ``:math:`x``` becomes ``$x$`` and a ``.. math::`` block a ``$$ ... $$`` block, which
  ``pymdownx.arithmatex`` (generic mode) hands to MathJax.

The source docstrings stay numpydoc, as ``help()`` and IDEs show them.
"""

from __future__ import annotations

import html
import re
import textwrap
from typing import Any

import griffe

ROLES = ("class", "func", "meth", "attr", "mod", "data", "exc", "obj", "const", "py:class",
         "py:func", "py:meth", "py:attr", "py:mod", "py:data", "py:exc", "py:obj")
_ROLE = re.compile(r":(?P<role>" + "|".join(re.escape(r) for r in ROLES)
                   + r"):`(?P<body>[^`]+)`")
_MATH_ROLE = re.compile(r":math:`(?P<tex>[^`]+)`")
_MATH_DIRECTIVE = re.compile(r"^(?P<indent>[ \t]*)\.\. math::[ \t]*(?P<inline>\S.*)?$")
_CALLABLE = {"func", "meth", "py:func", "py:meth"}


def _resolve(obj: griffe.Object, name: str) -> str:
    """The full path of ``name`` as seen from the scope of ``obj`` (``name`` itself when it
    is absolute or cannot be resolved there)."""
    name = name.lstrip(".")
    head, _, rest = name.partition(".")
    try:
        path = obj.resolve(head)
    except Exception:  # not a name of this scope: absolute, or outside the package
        return name
    return f"{path}.{rest}" if rest else path


def _role(obj: griffe.Object, match: re.Match[str]) -> str:
    body = match["body"].strip()
    explicit = re.fullmatch(r"(?P<title>.+?)\s*<(?P<target>[^<>]+)>", body)
    if explicit:
        title, target = explicit["title"], explicit["target"]
    else:
        target = body.lstrip("!")
        short = target.startswith("~")
        target = target.lstrip("~")
        title = target.rsplit(".", 1)[-1] if short else target.lstrip(".")
        if match["role"] in _CALLABLE and not title.endswith(")"):
            title += "()"
    if body.startswith("!"):
        return f"<code>{html.escape(title)}</code>"
    identifier = _resolve(obj, target.lstrip("~"))
    return (f'<autoref identifier="{html.escape(identifier, quote=True)}" optional>'
            f"<code>{html.escape(title)}</code></autoref>")


def _math_blocks(text: str) -> str:
    """``.. math::`` directives (an indented block, or the formula on the directive's line)
    as ``$$`` blocks at the directive's indentation."""
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _MATH_DIRECTIVE.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m["indent"]
        body = [m["inline"]] if m["inline"] else []
        i += 1
        block: list[str] = []
        while i < len(lines) and (not lines[i].strip() or
                                  len(lines[i]) - len(lines[i].lstrip()) > len(indent)):
            block.append(lines[i])
            i += 1
        while block and not block[-1].strip():  # the blank lines after the block stay text
            block.pop()
            i -= 1
        body += textwrap.dedent("\n".join(block)).strip("\n").splitlines()
        body = [b for b in body if not b.strip().startswith(":")]  # :label: and the like
        if out and out[-1].strip():
            out.append("")
        out += [f"{indent}$$"] + [f"{indent}{b}" if b.strip() else "" for b in body]
        out += [f"{indent}$$"]
        if i < len(lines) and lines[i].strip():
            out.append("")
    return "\n".join(out)


def convert(text: str, obj: griffe.Object) -> str:
    """The docstring ``text`` of ``obj`` with its RST roles and math in Markdown."""
    if ":" not in text:
        return text
    text = _math_blocks(text)
    text = _MATH_ROLE.sub(lambda m: f"${m['tex'].strip()}$", text)
    return _ROLE.sub(lambda m: _role(obj, m), text)


class RSTDocstrings(griffe.Extension):
    """Rewrite every docstring of a loaded package (see the module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self._walk(pkg, set())

    def _walk(self, obj: griffe.Object, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.docstring is not None:
            obj.docstring.value = convert(obj.docstring.value, obj)
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, seen)
