"""Inter-process communication: shared-memory mailboxes (seqlock slots, telemetry ring),
their record layouts, and the typed links that drivers and the simulation use over them."""
