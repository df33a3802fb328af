"""Classes kept as Python classes in the compiled build (:mod:`formation.compiled`).

mypyc makes a class "native": its attributes hold exactly their declared types, checked on
every assignment. A parameter set whose constructor takes more than its fields' types (a
float for a pair, normalised in ``__post_init__``) must stay a Python class, so that compiled
or not it takes the same input and refuses bad input with the same message. mypyc keeps any
class with a decorator it does not know as a Python class: :func:`python_class` is that
decorator, and does nothing else.
"""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")


def python_class(cls: type[T]) -> type[T]:
    """Mark ``cls`` to stay a Python class when its module is compiled by mypyc."""
    return cls
