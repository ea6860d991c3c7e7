"""hdlr-gateway: the daemon (runtime, ipc, bus), its configuration and its command line."""
