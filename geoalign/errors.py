"""The one exception type the CLI turns into a single clear error line."""


class GeoalignError(Exception):
    """A user-facing error: bad input, a malformed store, an impossible request."""
