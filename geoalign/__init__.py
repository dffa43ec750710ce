"""geoalign: global geo-alignment of vehicle drives and aerial data for learned localization."""

__version__ = "0.1.0"
