"""The fault table's CI subset (issue 17): the same code as ``hdlr-gateway sim scenario
faults``, on a real gateway with its embedded simulation, for a few faults of each kind:
a visual source lost (the mode degrades, no HALT), the encoders lost (HALT within 2 loop
periods of the estimate being gone, valves zero at the simulated controller), the camera
process killed (a source loss, restarted), and the supervisor killed (children exit,
nothing left in /dev/shm, the next start is clean).  Every row must do what it should; how
long it took against the bounds is printed, not asserted (a shared 2-core CI machine's
figure as much as the gateway's: the scenario's full table on a quiet machine judges it)."""

from __future__ import annotations

import pytest
import yaml

from gateway.config import default_config_path
from gateway.scenarios.faults import fault_names, run_faults, write_table

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]

SUBSET = ["marker stopped", "all encoders stopped", "SIGKILL camera", "SIGKILL supervisor"]


def test_the_subset_names_real_rows():
    assert set(SUBSET) <= set(fault_names())


def test_fault_table_subset(tmp_path):
    base = yaml.safe_load(default_config_path().read_text())
    rows = run_faults(base, tmp_path, "mock", SUBSET, recover_timeout_s=120.0, log=lambda line: None)
    md, csv_path = write_table(rows, tmp_path, "CI subset")
    table = md.read_text()
    assert [r.fault for r in rows] == SUBSET, table
    print(table)
    wrong = [(r.fault, r.why) for r in rows if r.why]
    assert not wrong, table
    late = [r for r in rows if r.late]
    assert csv_path.read_text().count("PASS") == len(SUBSET) - len(late), table
