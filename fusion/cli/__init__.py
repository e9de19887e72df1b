"""The ``pivot`` command line: ``main`` is the registry of command groups, one module a group,
``_args`` the flags and rules they share."""
