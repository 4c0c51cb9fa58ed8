"""Bounded YAML reading for files we do not trust (parameter files, ``.timestamp`` files).

PyYAML's ``safe_load`` is safe from code execution, not from cost or surprise: nested
collections recurse in the composer (``RecursionError``), a few hundred bytes of aliases expand
to gigabytes, and YAML 1.1 reads ``1:30`` as 90, ``0o17`` as 15, ``1_000`` as 1000 and
``2001-12-14`` as a date. :func:`load_bounded_yaml` therefore

* refuses a document larger than ``max_bytes`` before parsing it,
* refuses aliases, anchors and explicit tags (none of our files needs them),
* refuses nesting deeper than ``max_depth`` and more than ``max_nodes`` nodes, checked while
  the document is composed (before the deep part is reached),
* resolves only plain scalars: ``true``/``false`` (and YAML 1.1's ``yes``/``no``/``on``/
  ``off``), ``null``/``~``/empty, decimal integers (``-12``, at most 100 digits), decimal
  floats (``0.05``, ``1e-3``, ``.5``) and ``.inf``/``-.inf``/``.nan``; everything else
  (sexagesimal, octal, hex, underscores, a leading zero as in ``012``, dates, ``<<`` merge
  keys) stays a string, which a typed parameter then refuses,
* refuses a mapping that gives the same key twice,

and raises the caller's error class (a :class:`~rolling_bonxai.errors.RollingBonxaiError`)
for every problem, never a foreign exception.
"""

from __future__ import annotations

import re
import reprlib
from typing import Any, Final

import yaml

from rolling_bonxai.errors import RollingBonxaiError

__all__ = ["dump_yaml", "load_bounded_yaml", "short_repr"]

_SHORT_REPR_CHARS: Final = 60


_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 6
_REPR.maxstring = _REPR.maxother = _SHORT_REPR_CHARS
_REPR.maxlong = 40


def short_repr(value: object, limit: int = _SHORT_REPR_CHARS) -> str:
    """``repr(value)`` cut to about ``limit`` characters, for error messages.

    Large values (a 10 kB string, a list of 5,000 items, a 4000-digit int) are never echoed
    whole: containers show their first items and nesting levels only (:mod:`reprlib`).
    """
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"<int of {value.bit_length()} bits>"
    try:
        text = _REPR.repr(value)
    except (RecursionError, ValueError):
        return f"<{type(value).__name__}>"
    if len(text) <= limit:
        return text
    return f"{text[: limit - 3]}... ({len(text)} characters)"


_INT_RE: Final = re.compile(r"[-+]?(?:0|[1-9][0-9]{0,99})\Z")
_FLOAT_RE: Final = re.compile(
    r"(?:[-+]?(?:[0-9]{1,30}\.[0-9]{0,30}|\.[0-9]{1,30})(?:[eE][-+]?[0-9]{1,3})?"
    r"|[-+]?[0-9]{1,30}[eE][-+]?[0-9]{1,3}"
    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))\Z"
)
_BOOL_RE: Final = re.compile(
    r"(?:yes|Yes|YES|no|No|NO|true|True|TRUE|false|False|FALSE|on|On|ON|off|Off|OFF)\Z"
)
_NULL_RE: Final = re.compile(r"(?:~|null|Null|NULL|)\Z")


class _BoundedLoader(yaml.SafeLoader):
    """A ``SafeLoader`` with strict scalar resolution and limits checked while composing."""

    yaml_implicit_resolvers: dict[Any, Any] = {}  # noqa: RUF012 - PyYAML's class registry

    max_depth = 16
    max_nodes = 10_000

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event: Any = self.peek_event()  # type: ignore[no-untyped-call]
        if isinstance(event, yaml.AliasEvent):
            raise _RefusedError(event.start_mark, "aliases (*name) are not allowed")
        if getattr(event, "anchor", None) is not None:
            raise _RefusedError(event.start_mark, "anchors (&name) are not allowed")
        if getattr(event, "tag", None) is not None:
            raise _RefusedError(event.start_mark, "explicit tags (!!type) are not allowed")
        self._nodes += 1
        if self._nodes > self.max_nodes:
            raise _RefusedError(event.start_mark, f"more than {self.max_nodes} values")
        self._depth += 1
        try:
            if self._depth > self.max_depth:
                raise _RefusedError(event.start_mark, f"nested deeper than {self.max_depth} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: set[object] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:
                raise _RefusedError(key_node.start_mark, "a mapping key must be a scalar") from None
            if duplicate:
                raise _RefusedError(key_node.start_mark, f"key {short_repr(key)} is given twice")
        return super().construct_mapping(node, deep=deep)


for _tag, _regexp, _first in (
    ("tag:yaml.org,2002:bool", _BOOL_RE, list("yYnNtTfFoO")),
    ("tag:yaml.org,2002:null", _NULL_RE, ["~", "n", "N", ""]),
    ("tag:yaml.org,2002:int", _INT_RE, list("-+0123456789")),
    ("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789.")),
):
    _BoundedLoader.add_implicit_resolver(_tag, _regexp, _first)


class _RefusedError(Exception):
    """A limit was hit while composing (converted to the caller's error class)."""

    def __init__(self, mark: Any, problem: str) -> None:
        super().__init__(problem)
        self.mark = mark
        self.problem = problem


def _where(source: str, mark: Any) -> str:
    if mark is None:
        return source
    return f"{source}, line {mark.line + 1}, column {mark.column + 1}"


def load_bounded_yaml(
    text: str | bytes,
    *,
    source: str,
    error: type[RollingBonxaiError],
    max_bytes: int,
    max_depth: int = 16,
    max_nodes: int = 10_000,
) -> object:
    """Parse one YAML document from an untrusted file within fixed limits.

    Args:
        text: The document (bytes are decoded as UTF-8).
        source: Name used in error messages (the file path).
        error: Exception class raised for every problem, e.g. ``ConfigError``.
        max_bytes: Larger documents are refused before parsing.
        max_depth: Deepest nesting of collections allowed (a flat mapping is depth 2).
        max_nodes: Most scalars and collections allowed.

    Returns:
        The document as plain dicts, lists, str, int, float, bool and None.

    Raises:
        RollingBonxaiError: Of class ``error``, naming ``source`` (with line and column when
            known) and the problem: too large, not UTF-8, a syntax error, an alias, an anchor,
            a tag, too deep, too many values, a repeated key.
    """
    size = len(text.encode("utf-8") if isinstance(text, str) else text)
    if size > max_bytes:
        raise error(f"{source}: file is {size} bytes, more than the {max_bytes} allowed")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as err:
            raise error(f"{source}: not UTF-8 text (byte {err.start})") from None
    loader: _BoundedLoader | None = None
    try:
        loader = _BoundedLoader(text)
        loader.max_depth = max_depth
        loader.max_nodes = max_nodes
        return loader.get_single_data()
    except _RefusedError as err:
        raise error(f"{_where(source, err.mark)}: {err.problem}") from None
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        problem = err.problem or err.context or "syntax error"
        raise error(f"{_where(source, mark)}: YAML syntax error: {problem}") from None
    except yaml.YAMLError as err:
        raise error(f"{source}: YAML error: {short_repr(str(err), 200)}") from None
    except (RecursionError, ValueError, OverflowError, MemoryError) as err:
        raise error(f"{source}: cannot parse: {type(err).__name__}") from None
    finally:
        if loader is not None:
            loader.dispose()


class _QuotingDumper(yaml.SafeDumper):
    """``SafeDumper`` that also quotes strings our loader would read as something else."""


for _tag, _regexp, _first in (
    ("tag:yaml.org,2002:int", _INT_RE, list("-+0123456789")),
    ("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789.")),
):
    _QuotingDumper.add_implicit_resolver(_tag, _regexp, _first)


def dump_yaml(data: object) -> str:
    """Block-style YAML that :func:`load_bounded_yaml` reads back to equal plain data.

    Args:
        data: Plain dicts, lists, str, int, float, bool and None (keys keep their order).

    Returns:
        The YAML text; strings that look like numbers to either reader are quoted.
    """
    return yaml.dump(
        data,
        Dumper=_QuotingDumper,
        sort_keys=False,
        default_flow_style=False,
        allow_unicode=True,
    )
