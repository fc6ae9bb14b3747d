"""One exception type for every user-facing failure.

The CLI turns an ``NhError`` into a one-line message and a non-zero exit; anything
else escaping is a bug in nhcodegen and keeps its traceback.
"""


class NhError(Exception):
    """A problem the user can fix: bad input, missing tool, failed build."""


class ProblemError(NhError):
    """A problem definition failed validation; the message names the field."""


class NetworkFileError(NhError):
    """A saved network is missing, corrupt or does not fit the problem."""
