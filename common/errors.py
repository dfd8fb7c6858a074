"""The one exception tree of ftbridge.

Every error the package raises on purpose derives from :class:`FtBridgeError`, so a caller
can catch the whole family in one place. Bad arguments to a function raise ``ValueError``
(or a subclass that also derives from it); operating-system errors are wrapped with
``raise ... from err`` so the cause stays attached.
"""


class FtBridgeError(Exception):
    """Root of every error raised by ftbridge."""


class ConfigError(FtBridgeError, ValueError):
    """A configuration value is missing, of the wrong type or out of range.

    The message names the offending key (``section.key``) and says what is expected.
    """


class DatasetError(FtBridgeError, ValueError):
    """A dataset file is malformed; the message names the file, row and column."""


class EstimationError(FtBridgeError):
    """An estimation problem cannot be solved reliably from the data given.

    Raised, for example, when the motion set of a hand-eye calibration has too little
    rotation diversity, or when too few static poses were supplied.
    """


class PlotError(FtBridgeError):
    """A plot cannot be drawn (matplotlib missing) or written."""
