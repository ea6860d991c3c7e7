"""Recording to MCAP, deterministic replay, export, reports and the Foxglove bridge.

``channels`` (topics, schemas, the conversion of telemetry into messages), ``recorder``
(the io process's MCAP writer thread), ``reader`` (reads finished and crashed files),
``replay``, ``export``, ``report``, ``foxglove_bridge``.  README "Recording" documents them.
"""
