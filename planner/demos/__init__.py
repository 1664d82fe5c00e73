"""Demonstrations: TrajAir scenes of KBTP traffic read into tracks and training windows, and a stochastic pilot
model that generates such traffic (the embedded default set).

The modules (import them directly: this package re-exports nothing):

- ``planner.demos.tracks``: scene files read into per-aircraft 1 Hz tracks (``read_tracks``), each labelled with
  the goal its flight reached (``track_goal``); ``split_tracks`` splits them by scene file.
- ``planner.demos.windows``: fixed-length history/future windows of tracks, the training samples of the learned
  policies (``Windows``, ``make_windows``).
- ``planner.demos.pilot``: the stochastic pilot model: traffic and noise parameters (``PilotModelConfig``), a plan
  per flight (arrivals and departures, compliant or breaking a rule) and flying the plans with
  ``core.kinematic.step``. It knows nothing of files.
- ``planner.demos.store``: a generated set on disk: ``generate_demos`` (days of traffic from the pilot model,
  written as TrajAir scenes with a manifest and a compliance report), ``load_demo_set``, ``DemoSet``,
  ``FlightInfo``, and the embedded default set (``default_demos``).

Dependencies point one way: ``store`` imports ``pilot`` and ``tracks``; ``windows`` imports ``tracks``; ``tracks``
and ``pilot`` import neither of the others.

Files (TrajAir's format, see ``planner.traces``): one scene per text file, space-delimited rows
``Frame ID x y z headwind crosswind``; Frame in seconds at 1 Hz, x y z in kilometres in the runway frame
(z MSL), wind in m/s. ``headwind`` is the wind component along +x (the direction the air moves toward), so it
is positive when the wind favours runway 26; ``crosswind`` is the component along +y. Together they are the
(wx, wy) air-mass velocity that ``core.kinematic.step`` takes. A generated set has TrajAir's layout,
``processed_data/{train,test}/*.txt``, plus a ``manifest.json`` (see ``planner.demos.store``).

Everything the modules return is SI: metres (runway frame, z MSL), seconds, m/s.
"""
