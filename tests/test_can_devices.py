"""The simulation's CAN devices (sim_drivers/can_devices.py, cia406_node.py) seen from a CANopen master."""

from __future__ import annotations

import threading
import time

import canopen
import pytest
from canopen.sdo import SdoAbortedError
from pydantic import ValidationError

from drivers.cia406 import EncoderScaling, cia406_dictionary, joint_to_counts, raw_position
from sim_drivers.can_devices import CanEncoderDevices

NODE = {"joint": "a", "node_id": 5, "counts_per_rev": 4096, "revolutions": 16, "direction": -1}


@pytest.fixture
def no_leftover_threads():
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and set(threading.enumerate()) - before:
        time.sleep(0.02)
    assert not set(threading.enumerate()) - before


def master(dev: CanEncoderDevices) -> tuple[canopen.Network, canopen.RemoteNode]:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.1
    net.connect(interface="socketcand", channel="can0", host="127.0.0.1", port=dev.port)
    node = net.add_node(5, cia406_dictionary(5, EncoderScaling(counts_per_rev=4096, revolutions=16)))
    return net, node


def test_config_errors_name_what_is_wrong():
    with pytest.raises(ValueError, match=r"joint\(s\) \['x'\] not in the kinematics"):
        CanEncoderDevices({"nodes": [NODE | {"joint": "x"}]}, ["a"], lambda: [0.0])
    with pytest.raises(ValidationError, match="node_id used by more than one node"):
        CanEncoderDevices({"nodes": [NODE, NODE | {"joint": "b"}]}, ["a", "b"], lambda: [0.0, 0.0])
    with pytest.raises(ValidationError, match="127.0.0.1"):
        CanEncoderDevices({"host": "0.0.0.0", "nodes": [NODE]}, ["a"], lambda: [0.0])


def test_node_answers_sdo_with_the_truth_and_refuses_bad_pdo_mappings(no_leftover_threads):
    value = [0.25]
    with CanEncoderDevices({"port": 0, "nodes": [NODE]}, ["a"], lambda: list(value)) as dev:
        net, node = master(dev)
        try:
            assert node.sdo[0x1000].raw == 0x00020196
            node.nmt.send_command(0x01)
            node.sdo[0x1800][5].raw = 2
            time.sleep(0.05)  # the event timer samples the truth
            s = EncoderScaling(counts_per_rev=4096, revolutions=16, direction=-1)
            assert node.sdo[0x6004].raw == raw_position(joint_to_counts(0.25, s), s)
            with pytest.raises(SdoAbortedError) as e:
                node.sdo[0x1A00][2].raw = 0x60300110  # mapping while sub 0 is not 0
            assert e.value.code == 0x08000022
            node.sdo[0x1A00][0].raw = 0
            with pytest.raises(SdoAbortedError) as e:
                node.sdo[0x1A00][1].raw = 0x60000010  # operating parameters: not mappable
            assert e.value.code == 0x06040041
            with pytest.raises(SdoAbortedError) as e:
                node.sdo[0x1A00][1].raw = 0x70000020  # no such object
            assert e.value.code == 0x06020000
            for k in range(1, 4):
                node.sdo[0x1A00][k].raw = 0x60040020
            with pytest.raises(SdoAbortedError) as e:
                node.sdo[0x1A00][0].raw = 3  # 96 bits do not fit in a CAN frame
            assert e.value.code == 0x06040042
        finally:
            net.disconnect()


def test_broken_truth_source_makes_the_nodes_hold_not_raise(no_leftover_threads):
    calls = [0]

    def truth():
        calls[0] += 1
        if calls[0] > 20:
            raise RuntimeError("plant gone")
        return [0.5]

    with CanEncoderDevices({"port": 0, "nodes": [NODE]}, ["a"], truth) as dev:
        net, node = master(dev)
        try:
            node.nmt.send_command(0x01)
            node.sdo[0x1800][5].raw = 1
            deadline = time.monotonic() + 2.0
            while dev.status()["truth_errors"] < 10 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert dev.status()["truth_errors"] >= 10
            assert dev.status()["nodes"][5]["pdos"] > 20  # PDOs went on with the held value
            s = EncoderScaling(counts_per_rev=4096, revolutions=16, direction=-1)
            assert node.sdo[0x6004].raw == raw_position(joint_to_counts(0.5, s), s)
            with pytest.raises(ValueError, match="unknown encoder fault"):
                dev.set_fault(5, "melt")
            with pytest.raises(KeyError, match="no simulated encoder node"):
                dev.set_fault(9, "freeze")
            with pytest.raises(ValueError, match="gateway-side"):
                dev.set_gateway_fault("melt")
        finally:
            net.disconnect()
