"""atheris: the config loader.  Any text: a config or a ConfigError, nothing else."""

import sys

import atheris

with atheris.instrument_imports():
    from gateway.config import ConfigError, load_config_text


def test_one_input(data: bytes) -> None:
    text = atheris.FuzzedDataProvider(data).ConsumeUnicodeNoSurrogates(4096)
    try:
        load_config_text(text, "fuzz.yaml")
    except ConfigError:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
