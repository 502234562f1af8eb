"""The one ``--help`` formatter of the project's command lines (``companion`` and ``sitl-stub``)."""

from __future__ import annotations

import argparse
import re

__all__ = ["HelpFormatter"]

_RST_LITERAL = re.compile(r"``([^`]+)``")
_RST_UNDERLINE = re.compile(r"^\s*[-=~]{3,}\s*$", re.MULTILINE)


def _plain(text: str) -> str:
    """Docstring markup (````x````, ``::``, section underlines) as plain text for ``--help``."""
    text = _RST_LITERAL.sub(r"\1", text)
    text = _RST_UNDERLINE.sub("", text)
    text = re.sub(r"::\s*$", ":", text, flags=re.MULTILINE)
    return re.sub(r"\n{3,}", "\n\n", text)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The one ``--help`` formatter of every subcommand.

    Keeps the description's paragraphs, strips docstring markup, and shows each option's default
    once (``(default: X)``), unless the help text already states it or there is none to show.
    """

    def _fill_text(self, text, width, indent):
        import textwrap

        out = []
        for para in _plain(text).strip("\n").split("\n\n"):
            lines = para.splitlines()
            if any(line[:1].isspace() or line.lstrip()[:1] in "*|=-" for line in lines):
                out.append("\n".join(indent + line for line in lines))  # lists, tables, code: as written
            else:
                out.append(textwrap.fill(" ".join(line.strip() for line in lines), width,
                                         initial_indent=indent, subsequent_indent=indent))
        return "\n\n".join(out)

    def _get_help_string(self, action):
        text = _plain(action.help or "")
        if "default" in text or "%(default)" in text:
            return text
        if action.default in (None, False, argparse.SUPPRESS) or action.option_strings == [] \
                or isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            return text
        if action.default == [] or action.default == ():
            return text
        return f"{text} (default: %(default)s)"
