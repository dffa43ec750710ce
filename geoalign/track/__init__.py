"""Localization along a drive: the learned localizer per 0.5 s window, fused with the odometry in
an SE(2) EKF with a Mahalanobis gate, loss and re-acquisition (docs/tracking.md)."""

from geoalign.track.batch import BatchTracker
from geoalign.track.config import TrackerConfig
from geoalign.track.filter import FilterStep, Measurement, TrackFilter
from geoalign.track.tracker import Tracker, TrackEstimate
from geoalign.track.window import TrackWindow, replay_windows

__all__ = [
    "BatchTracker",
    "FilterStep",
    "Measurement",
    "TrackEstimate",
    "TrackFilter",
    "Tracker",
    "TrackerConfig",
    "TrackWindow",
    "replay_windows",
]
