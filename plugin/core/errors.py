"""StripCal's exception tree.

Every error a user can cause derives from :class:`StripCalError`. Messages name the
file, the offending value and the limit or what to do (laspy's style), e.g.::

    TrajectoryError: t.out: size 1000 bytes is not a multiple of the 136-byte SBET record
    (7 records and 48 bytes left over); the file is truncated or not an SBET.

The CLI turns any StripCalError into a one-paragraph message and exit status 2;
QGIS glue turns it into QgsProcessingException / a message-bar error.
"""


class StripCalError(Exception):
    """Base of every error StripCal raises on purpose."""

    exit_code = 2


class InputError(StripCalError):
    """An input file or value is unusable."""


class LasError(InputError):
    """A LAS/LAZ file cannot be read or lacks what calibration needs."""


class TrajectoryError(InputError):
    """A trajectory file is unreadable, inconsistent or does not cover the strips."""


class TimeSystemError(InputError):
    """Point and trajectory times cannot be brought into one time system."""


class CrsError(InputError):
    """Missing, conflicting or unusable coordinate reference system."""


class ConfigError(StripCalError):
    """A configuration key is unknown, missing, of the wrong type or out of range.

    The message always names the key (``key`` attribute too)."""

    def __init__(self, key, message):
        self.key = key
        self.detail = message
        super().__init__(f"config key '{key}': {message}")


class DocumentError(InputError):
    """A JSON document StripCal reads (calibration.json) has a bad value: the message names the
    file and the key (``path``, ``key`` attributes too)."""

    def __init__(self, path, key, message):
        self.path, self.key, self.detail = path, key, message
        super().__init__(f"{path}: key '{key}': {message}")


class GeometryError(StripCalError):
    """The data cannot support the requested computation (no planes, no overlap...)."""


class AdjustmentError(StripCalError):
    """The adjustment cannot be set up or does not converge."""


class OutputError(StripCalError):
    """An output cannot be written where asked (inside inputs, not writable, disk full)."""


class Cancelled(StripCalError):
    """The user cancelled; partial outputs have been removed."""

    exit_code = 130
