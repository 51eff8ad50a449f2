"""Markdown pages generated from a template, and the hand-written parts of such a page kept.

A template is markdown with three kinds of tags:

    {{name}}                 the value `name` of the context
    {{#name}}...{{/name}}    kept when the context's `name` holds, left out when it does not
    {{^name}}...{{/name}}    kept when it does not hold
    {{! a note }}            a note to the template's reader, left out

A section or note tag alone on its line takes that line's end with it, so a section of whole
lines leaves no empty line behind. Sections nest (under other names).

A generated page lies between a BEGIN and an END marker line (HTML comments, which markdown does
not show); `merge_generated` puts new generated text between them and keeps what the page holds
before and after them as it was written.
"""
from __future__ import annotations

import re
from typing import Any, Mapping

_STANDALONE = re.compile(r"^[ \t]*(\{\{[#^/!][^}]*\}\})[ \t]*\n", re.MULTILINE)
_NOTE = re.compile(r"\{\{![^}]*\}\}")
_SECTION = re.compile(r"\{\{([#^])(\w+)\}\}(.*?)\{\{/\2\}\}", re.DOTALL)
_VALUE = re.compile(r"\{\{(\w+)\}\}")
_LEFT = re.compile(r"\{\{[#^/!]\w*")

BEGIN = "<!-- BEGIN generated"
END = "<!-- END generated"


class TemplateError(ValueError):
    """A template whose tags do not pair up, or a value the context lacks."""


def _sections(text: str, context: Mapping[str, Any]) -> str:
    def keep(m: re.Match) -> str:
        holds = bool(context.get(m.group(2)))
        return _sections(m.group(3), context) if holds == (m.group(1) == "#") else ""

    return _SECTION.sub(keep, text)


def render(template: str, context: Mapping[str, Any]) -> str:
    """`template` with its sections kept or left out and its values filled in from `context`."""
    text = _NOTE.sub("", _STANDALONE.sub(r"\1", template))
    text = _sections(text, context)
    left = _LEFT.search(text)
    if left:
        raise TemplateError(f"the template's tag {left.group(0)}...}} has no partner")

    def value(m: re.Match) -> str:
        if m.group(1) not in context:
            raise TemplateError(f"the template asks for {{{{{m.group(1)}}}}}, which the context does not give")
        return str(context[m.group(1)])

    return _VALUE.sub(value, text)


def _marker_line(text: str, marker: str) -> tuple[int, int] | None:
    """Start and end (past its line end) of the first line of `text` that begins with `marker`."""
    m = re.search(rf"^{re.escape(marker)}.*(\n|$)", text, re.MULTILINE)
    return (m.start(), m.end()) if m else None


def merge_generated(existing: str | None, generated: str, begin: str, end: str, where: str = "the page") -> str:
    """The page `generated` between the marker lines `begin` and `end` (each starting with
    `BEGIN` / `END`), with what `existing` holds before its BEGIN line and after its END line
    kept as it is. A page without markers (none yet, or one generated before the markers) is
    generated in full."""
    if not begin.startswith(BEGIN) or not end.startswith(END):
        raise ValueError(f"markers must start with {BEGIN!r} and {END!r}")
    block = f"{begin}\n{generated}{end}\n"
    if not existing:
        return block
    b, e = _marker_line(existing, BEGIN), _marker_line(existing, END)
    if b is None and e is None:
        return block
    if b is None or e is None:
        raise ValueError(f"{where} has a {'BEGIN' if e is None else 'END'} marker of its generated part without "
                         f"its partner: fix the markers by hand before generating it again")
    if e[0] < b[1]:
        raise ValueError(f"{where} has the END marker of its generated part before its BEGIN marker: fix the "
                         f"markers by hand before generating it again")
    return existing[:b[0]] + block + existing[e[1]:]
