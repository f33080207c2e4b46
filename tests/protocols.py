"""Structural checks of an object against a ``typing.Protocol``, by signature and type, not by name only.

``isinstance(obj, SomeRuntimeCheckableProtocol)`` only checks that the members exist: a backend whose
``set_exposure`` takes no argument, or whose ``identity`` is a string, passes it. :func:`assert_implements`
checks what a caller relies on: each data member's value has its annotated type, and each method accepts
the protocol's parameters under the same names and kinds.
"""

from __future__ import annotations

import inspect
import typing


def _protocol_members(protocol: type) -> tuple[dict[str, object], list[str]]:
    hints = typing.get_type_hints(protocol)
    methods = [n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")]
    return {n: t for n, t in hints.items() if n not in methods}, methods


def _params(fn: object) -> list[tuple[str, inspect._ParameterKind]]:
    return [(p.name, p.kind) for p in inspect.signature(fn).parameters.values() if p.name != "self"]


def assert_implements(obj: object, protocol: type) -> None:
    """Fail (AssertionError naming the member) unless ``obj`` provides every member of ``protocol``."""
    data, methods = _protocol_members(protocol)
    for name, annotation in data.items():
        assert hasattr(obj, name), f"{type(obj).__name__} lacks {protocol.__name__}.{name}"
        expected = typing.get_origin(annotation) or annotation
        assert isinstance(getattr(obj, name), expected), (
            f"{type(obj).__name__}.{name} is {type(getattr(obj, name)).__name__}, not {annotation}")
    for name in methods:
        member = getattr(obj, name, None)
        assert callable(member), f"{type(obj).__name__} lacks method {protocol.__name__}.{name}"
        want = _params(getattr(protocol, name))
        got = _params(member)
        assert got[:len(want)] == want, f"{type(obj).__name__}.{name}{inspect.signature(member)}: expected {want}"
        extra = got[len(want):]
        assert all(inspect.signature(member).parameters[n].default is not inspect.Parameter.empty
                   or k in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD) for n, k in extra), (
            f"{type(obj).__name__}.{name} needs arguments the protocol does not pass: {extra}")
