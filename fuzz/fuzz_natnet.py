"""atheris: the NatNet decoder (drivers/natnet_protocol.py).  Only NatNetDecodeError may leave it."""

import sys

import atheris

with atheris.instrument_imports():
    from drivers.natnet_protocol import NatNetDecodeError, Version, decode_packet

ALL_VERSIONS = [Version(*v) for v in ((2, 0), (2, 5), (2, 6), (2, 9), (2, 11), (3, 0), (4, 0), (4, 1))]


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    versions = [None, *ALL_VERSIONS]
    version = versions[fdp.ConsumeIntInRange(0, len(versions) - 1)]
    try:
        decode_packet(fdp.ConsumeBytes(fdp.remaining_bytes()), version)
    except NatNetDecodeError:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
