"""The project's error types: one clear line naming the input and what is wrong."""


class KneeNavError(Exception):
    """Bad input or a failed precondition; the CLI prints it on one line and exits non-zero."""


class InputError(KneeNavError):
    """An input file (recording, manifest, mesh, config) is missing, malformed or inconsistent."""

