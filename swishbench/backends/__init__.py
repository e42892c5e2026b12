"""Compute backends: built-ins plus third-party ones from the ``swishbench.backends``
entry-point group, all imported lazily (see :mod:`swishbench.backends.registry`)."""

from swishbench.backends.registry import available_backends, get_backend, list_backends

__all__ = ["available_backends", "get_backend", "list_backends"]
