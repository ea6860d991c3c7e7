"""atheris: every command payload through the gateway's own command table (handlers replaced
by recorders) and the sim/fault schema.  Only CommandError may leave; what passes is typed."""

import math
import sys

import atheris

with atheris.instrument_imports():
    from gateway.bus.commands import CommandError, SimFaultPayload, parse_payload
    from gateway.config import default_config_path, load_config_text
    from gateway.runtime.io_process import IoService


def _table():
    svc = IoService.__new__(IoService)
    svc.cfg = load_config_text(default_config_path().read_text(), default_config_path())
    names = ("cmd_start", "cmd_stop", "cmd_status", "cmd_apply")
    svc.calibration = type("C", (), {n: (lambda self, a: {}) for n in names})()
    table = svc.command_table()
    reached = []
    for name, c in list(table.commands.items()):
        table.commands[name] = type(c)(c.name, c.payload, lambda p: reached.append(p) or {}, c.summary)
        table._buckets[name].burst = table._buckets[name].tokens = 1e18
    return table, reached


TABLE, REACHED = _table()
NAMES = sorted(TABLE.commands)


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    name = NAMES[fdp.ConsumeIntInRange(0, len(NAMES) - 1)]
    raw = fdp.ConsumeBytes(fdp.remaining_bytes())
    REACHED.clear()
    try:
        TABLE.handle(name, raw)
    except CommandError:
        if REACHED:
            raise AssertionError("a refused payload reached its handler") from None
    for _, value in REACHED[0] if REACHED else ():
        if isinstance(value, float) and not math.isfinite(value):
            raise AssertionError(f"{name}: non-finite {value}")
    try:
        parse_payload(SimFaultPayload, raw)
    except CommandError:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
