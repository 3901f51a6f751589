"""The pose back ends of inference: what turns the pose network's estimates into the trajectory.

* ``"none"``: the pose network alone (one pass per frame pair; the fastest).
* ``"pair"``: each pair refined alone by photometric alignment on the predicted depth
  (:class:`~undeepvo.inference.refine.RefinedEngine`).
* ``"window"``: the poses of a sliding window of keyframes optimised jointly against their
  predicted depth (:class:`~undeepvo.inference.window.WindowEngine`).

Each starts from the network's pose and keeps its metric scale (the depth is metric). The cost
functions and what each back end costs are in ``docs/backends.md``.
"""

from __future__ import annotations

from undeepvo.errors import ConfigError

# The engines are imported where they are used: the CLI reads BACKENDS to build its parser, before
# anything needs torch (start-up time).

BACKENDS = ("none", "pair", "window")
DEFAULT_BACKEND = "pair"


def with_backend(engine, backend: str):
    """The :class:`~undeepvo.inference.engine.Engine` ``engine`` with the pose back end ``backend``
    (one of :data:`BACKENDS`) on top.

    An engine that already is a back end is returned as it is when it is that back end, and its
    base is re-wrapped otherwise, so a back end never sits on another.
    """
    from undeepvo.inference.engine import BackendEngine
    from undeepvo.inference.refine import RefinedEngine
    from undeepvo.inference.window import WindowEngine

    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend_name(engine) == backend:
        return engine
    base = engine.base if isinstance(engine, BackendEngine) else engine
    if backend == "pair":
        return RefinedEngine(base)
    if backend == "window":
        return WindowEngine(base)
    return base


def backend_name(engine) -> str:
    """Which of :data:`BACKENDS` the :class:`~undeepvo.inference.engine.Engine` ``engine`` is."""
    from undeepvo.inference.refine import RefinedEngine
    from undeepvo.inference.window import WindowEngine

    if isinstance(engine, RefinedEngine):
        return "pair"
    if isinstance(engine, WindowEngine):
        return "window"
    return "none"
