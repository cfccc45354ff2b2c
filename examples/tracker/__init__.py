"""G1 whole-body tracker in MuJoCo: ``track(reference) -> TrackResult`` and the streaming ``Tracker``.

Imports are lazy so that ``import examples.tracker`` does not load MuJoCo or Pinocchio.
"""

__all__ = ["Tracker", "TrackResult", "TrackerState", "track"]


def __getattr__(name):
    if name in __all__:
        from . import tracker

        return getattr(tracker, name)
    raise AttributeError(name)
