"""One exception type for every user-facing failure.

The CLI turns an ``NhError`` into a one-line message and a non-zero exit; anything
else escaping is a bug in nhcodegen and keeps its traceback.
"""


class NhError(Exception):
    """A problem the user can fix: bad input, missing tool, failed build.

    Library code words the message in the library's terms (``horizon 0: ...``) and names those
    arguments in ``args_named``; the CLI shows them as its flags (``--horizon 0: ...``)."""

    def __init__(self, message: str, *, args_named: tuple[str, ...] = ()):
        super().__init__(message)
        self.args_named = args_named

    def as_flags(self) -> str:
        """The message with the named arguments spelled as command-line flags."""
        import re

        text = str(self)
        for name in self.args_named:
            # the message may spell a multi-word argument as words ("closed-loop weight 3.0: ...")
            spelled = r"[ _-]".join(re.escape(word) for word in name.split("_"))
            text = re.sub(rf"(?<![\w-]){spelled}\b", "--" + name.replace("_", "-"), text, count=1)
        return text


class ProblemError(NhError):
    """A problem definition failed validation; the message names the field."""


class NetworkFileError(NhError):
    """A saved network is missing, corrupt or does not fit the problem."""
