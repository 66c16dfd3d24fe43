"""A griffe extension for the docs build (mkdocs.yml, mkdocstrings' ``extensions``): bench's option
dataclasses document their fields in docstrings that open with ``Args:`` and list the fields
unindented, which the Google parser reads as one paragraph of text. This rewrites such a class
docstring (in the loaded API only, never the source) into a summary line and an indented
``Args:`` section, so each field is a row of the rendered parameter table; a class that copies
its parent's docstring (``__doc__ = FinetuneOptions.__doc__``) gets that docstring too."""

from __future__ import annotations

import re

import griffe

OPENING = re.compile(r"^Args(?: \((?P<note>[^)]*)\))?:\n")


def _rewrite(text: str) -> str | None:
    match = OPENING.match(text)
    if not match:
        return None
    fields = text[match.end():].splitlines()
    note = match.group("note")
    summary = f"The options ({note})." if note else "The options, with their defaults."
    rows = []
    for line in fields:
        names, colon, desc = line.partition(": ")
        parts = re.split(r", | / ", names)
        if colon and not line.startswith(" ") and len(parts) > 1 and all(p.isidentifier() for p in parts):
            rows += [f"{name}: {desc}" for name in parts]  # "a, b: text" -> a row for each field
        else:
            rows.append(line)
    return summary + "\n\nArgs:\n" + "\n".join(f"    {row}" if row.strip() else "" for row in rows)


class OptionsDocstrings(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        self._walk(pkg)

    def _walk(self, obj) -> None:
        for member in obj.members.values():
            if member.is_alias:
                continue
            if member.is_class:
                self._fix(member)
            if member.is_module or member.is_class:
                self._walk(member)

    def _fix(self, cls) -> None:
        if cls.docstring is None and "__doc__" in cls.members:  # __doc__ = Parent.__doc__
            value = str(getattr(cls.members["__doc__"], "value", ""))
            parent = value.removesuffix(".__doc__")
            for base in cls.resolved_bases:
                if base.name == parent and base.docstring is not None:
                    cls.docstring = griffe.Docstring(base.docstring.value, parent=cls)
        if cls.docstring is not None:
            text = _rewrite(cls.docstring.value)
            if text is not None:
                cls.docstring = griffe.Docstring(text, lineno=cls.docstring.lineno, endlineno=cls.docstring.endlineno,
                                                 parent=cls, parser=cls.docstring.parser,
                                                 parser_options=cls.docstring.parser_options)
