"""atheris: the encoder driver's CAN frame path (PDO callbacks) and the hub's socketcand parser.
Nothing may escape; a PDO never counts an internal error nor publishes a non-finite valid joint."""

import sys

import atheris

with atheris.instrument_imports():
    import numpy as np
    import yaml

    from drivers.base import DriverContext
    from drivers.canopen_encoders import CanopenEncoders
    from gateway.config import default_config_path
    from sim_drivers.can_hub import parse_send

DEFAULT = yaml.safe_load(default_config_path().read_text())
NAMES = tuple(j["name"] for j in DEFAULT["kinematics"]["joints"])


class Recorder:
    def write(self, t_ns, valid, **fields):
        valid = np.asarray(valid, bool)
        if not np.all(np.isfinite(np.asarray(fields["positions"], float)[valid])):
            raise AssertionError("a valid joint with a non-finite position was published")


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    now = [10_000_000_000]
    drv = CanopenEncoders(
        CanopenEncoders.Config.model_validate(DEFAULT["encoders"]["driver"]),
        DriverContext(name="encoders", output=Recorder(), clock_ns=lambda: now[0], joint_names=NAMES),
    )
    drv._channels = drv._build_channels()
    drv._bus_up = True
    for ch in drv._channels:
        ch.configured = True
    callbacks = [drv._pdo_cb(ch) for ch in drv._channels]
    for _ in range(fdp.ConsumeIntInRange(0, 30)):
        node = fdp.ConsumeIntInRange(0, len(callbacks) - 1)
        callbacks[node](0x181 + node, bytearray(fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 10))), fdp.ConsumeFloat())
        now[0] += fdp.ConsumeIntInRange(0, 50_000_000)
    if drv.counters["internal_errors"]:
        raise AssertionError(drv._last_error)
    try:
        parse_send(fdp.ConsumeUnicodeNoSurrogates(200))
    except ValueError:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
