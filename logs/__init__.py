"""Flight recording (MCAP): topic names and schemas (``topics``), the Foxglove views (``foxglove``), the recorder
(``recorder``), the recorder as a flight's sink (``sink``), and reading with crash recovery (``reader``).

The planner never imports this package; the app hands the planner's records to a ``sink.RecorderSink``.
"""
