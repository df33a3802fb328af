"""Where a bus configuration value came from, said in its error message.

A :class:`~bus.session.BusConfig` check says ``"field: why"`` (``"listen: secure mode accepts
only tls/ endpoints, got 'tcp/...'"``); the user set a variable, a scenario key or a flag. The
callers that merge them (``BusConfig.from_env``, :mod:`formation.placement`) know which, and
:func:`name_sources` puts it in the message.
"""

from __future__ import annotations

from collections.abc import Mapping


def name_sources(message: str, labels: Mapping[str, str]) -> str:
    """A failed check's ``"field: why"`` (``BusConfig``'s) with where the values came from:
    ``labels`` maps a field to its source (``FORMATION_ZENOH_LISTEN``, ``[bus] listen``,
    ``--secure``). The field's source leads (else the mode's or secure mode's), and the mode's
    and secure mode's are named too when the check is about them."""
    field, _, why = message.partition(": ")
    about = [k for k, words in (("mode", ("client", "router")), ("secure", ("secure", "TLS")))
             if k != field and k in labels and any(w in why for w in words)]  # fmt: skip
    first = labels.get(field) or (labels[about.pop(0)] if about else None)
    if first is None:
        return message
    notes = [f"with {labels[k]}" if k == "mode" else f"{labels[k]} asks for secure mode"
             for k in about if labels[k] != first]  # fmt: skip
    return f"{first}: {why}" + (f" ({'; '.join(notes)})" if notes else "")
