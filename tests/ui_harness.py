"""Starting the cabin UI, the router and the monitor as their console commands, and driving
the page with Debian's headless Chromium through Playwright (``playwright install`` cannot
download a browser here; .ci/run installs the ``chromium`` package)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

from harness import REPO, children_of, wait_for_port

CHROMIUM = os.environ.get("HDLR_CHROMIUM", "/usr/bin/chromium")
# Screenshots and page dumps the browser tests leave behind for a person to look at.
ARTIFACTS = Path(os.environ.get("HDLR_TEST_ARTIFACTS", REPO / "test-artifacts"))


def chromium_path() -> str:
    path = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    if not path:
        raise AssertionError(
            f"no Chromium at {CHROMIUM}: the browser tests need Debian's chromium package (.ci/run installs it)"
        )
    return path


class Command:
    """``python -m gateway.cli ARGS`` as a subprocess with its output in a log file."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gateway.cli", *args], stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO
        )

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self, timeout: float = 15.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                for pid in children_of(self.proc.pid):
                    try:
                        os.kill(pid, 9)
                    except ProcessLookupError:
                        pass
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()


class UiProcess(Command):
    def __init__(self, port: int, connect: str, log_path: Path, zenoh_config: Path | None = None) -> None:
        args = ["ui", "--listen", f"127.0.0.1:{port}", "--connect", connect]
        if zenoh_config is not None:
            args += ["--zenoh-config", str(zenoh_config)]
        super().__init__(args, log_path)
        self.url = f"http://127.0.0.1:{port}/"
        try:
            wait_for_port(f"tcp/127.0.0.1:{port}", 180.0)  # its imports, on a loaded machine
        except AssertionError:
            self.close()  # the caller never gets this object to close: leave no process behind
            raise

    def site(self) -> list[dict[str, Any]]:
        with urllib.request.urlopen(self.url + "api/site", timeout=10) as r:
            return json.loads(r.read())["gateways"]

    def wait_site(self, predicate, timeout: float, what: str) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout
        gateways: list[dict[str, Any]] = []
        while time.monotonic() < deadline:
            try:
                gateways = self.site()
            except OSError:  # a server starved by a loaded machine answers late: ask again
                time.sleep(0.2)
                continue
            if predicate(gateways):
                return gateways
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}; site: {gateways}\n{self.log()[-2000:]}")


def zenoh_user_file(path: Path, user: str, password: str) -> Path:
    """A client's Zenoh config (Zenoh's own format) that logs in as ``user``."""
    path.write_text(
        json.dumps(
            {
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
            }
        )
    )
    return path
