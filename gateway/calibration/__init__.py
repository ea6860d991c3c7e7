"""Live and offline calibration around ``core.calibration``: the ``cmd/calibration/*``
service, the trajectory and extrinsics file formats, and the report figures."""
