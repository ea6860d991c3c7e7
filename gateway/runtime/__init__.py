"""The daemon at run time: the supervisor and its processes (core, io, camera, sim), the
driver host, real-time set-up and systemd notification."""
