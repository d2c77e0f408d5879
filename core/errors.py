"""Exceptions shared by every stage."""


class InputError(ValueError):
    """Bad input from a user: a file, field or value that is not what was expected.

    The message names the file, field (and line where known) and what was expected.
    """


class RigFault(RuntimeError):
    """A fault of the rig or its link during a run (interlock, lost link, device error)."""
