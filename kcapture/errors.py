"""The project's error types. The CLI prints them as one line and exits 1."""


class KcaptureError(Exception):
    """Base of every error the CLI reports as one line (bad input, failed estimate)."""


class FormatError(KcaptureError, ValueError):
    """A file does not follow its schema in formats.md; the message names the file and key."""


class CalibrationError(KcaptureError):
    """An estimator could not produce a result; the message gives the counts."""
