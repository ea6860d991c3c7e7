"""Offline simulated scenarios (``hdlr-gateway sim scenario <name>``): each runs the
gateway's own code on simulated data and writes tables and figures."""
