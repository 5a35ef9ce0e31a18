"""The UDP transport against real receivers on loopback, carrying what the
outputs encode (VMC, VRChat, Live Link).

Receivers: python-osc's servers (VMC, VRChat), liblo's oscdump (VMC bundle),
a plain socket (Live Link). Everything binds ephemeral ports on 127.0.0.1
and every wait is bounded.
"""

from __future__ import annotations

import queue
import shutil
import socket
import struct
import subprocess
import threading
import time

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer, ThreadingOSCUDPServer

from dam_live.errors import ConfigError
from dam_live.live.clock import ManualClock
from dam_live.live.outputs import LiveLinkOutput, VmcOutput, VRChatOutput
from dam_live.live.udp import UdpSender
from dam_live.retarget import ARKIT_NAMES, Retargeter
from dam_live.wire.livelink import decode_livelink
from dam_live.wire.vmc import VmcBlendEncoder, encode_blend_frame

WAIT = 5.0  # seconds any single wait may take before the test fails


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def encoded(output, names, values, t: float = 0.0) -> list[bytes]:
    """The datagrams *output* makes of one frame of *values* (a stream bound to *names*)."""
    output.bind("s", names)
    return output.send("s", t, 0, np.asarray(values, dtype=np.float64)).datagrams


def recording_dispatcher():
    received: list[tuple[str, tuple]] = []
    dispatcher = Dispatcher()
    dispatcher.set_default_handler(lambda address, *args: received.append((address, args)))
    return dispatcher, received


def pump(server, received, until, deadline=WAIT):
    """Handle datagrams until *until(received)* or the deadline."""
    server.timeout = 0.2
    end = time.monotonic() + deadline
    while not until(received) and time.monotonic() < end:
        server.handle_request()


# --- VMC --------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(30)
@pytest.mark.parametrize("bundled", [True, False])
def test_vmc_arkit_frame_reaches_python_osc(rng, bundled):
    dispatcher, received = recording_dispatcher()
    server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    try:
        port = server.server_address[1]
        channels = ["JawOpen", "MouthFunnel", "MouthSmileLeft"]
        retargeter = Retargeter(channels, "arkit")
        values = retargeter.apply(rng.random(3))
        with UdpSender(port=port, name="vmc") as sender:
            assert sender.send_frame(encoded(VmcOutput(port=port, bundled=bundled), retargeter.targets, values))
            # to loopback a frame is one bundle (or one datagram per message, unbundled)
            output = VmcOutput(port=port, bundled=bundled)
            assert sender.stats()["sent"] == VmcBlendEncoder(
                retargeter.targets, bundled=bundled, max_datagram=output.max_datagram
            ).datagram_count == (1 if bundled else len(ARKIT_NAMES) + 1)
        pump(server, received, lambda r: any(a == "/VMC/Ext/Blend/Apply" for a, _ in r))
    finally:
        server.server_close()
    vals = [args for address, args in received if address == "/VMC/Ext/Blend/Val"]
    assert [name for name, _ in vals] == list(ARKIT_NAMES)
    np.testing.assert_array_equal(np.float32([v for _, v in vals]), values.astype(np.float32))
    assert received[-1] == ("/VMC/Ext/Blend/Apply", ())


@pytest.mark.network
@pytest.mark.timeout(30)
def test_vmc_vrm_frame_reaches_threading_server():
    dispatcher, received = recording_dispatcher()
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        retargeter = Retargeter(["JawOpen", "MouthPucker"], "vrm0")
        values = retargeter.apply(np.array([0.8, 0.0]))
        with UdpSender(port=server.server_address[1]) as sender:
            sender.send_frame(encoded(VmcOutput(), retargeter.targets, values))
        end = time.monotonic() + WAIT
        while len(received) < 6 and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(WAIT)
    assert dict(args for a, args in received if a == "/VMC/Ext/Blend/Val") == {
        "A": pytest.approx(0.8), "I": 0.0, "U": 0.0, "E": pytest.approx(0.32), "O": pytest.approx(0.24),
    }  # fmt: skip


@pytest.mark.network
@pytest.mark.timeout(30)
@pytest.mark.slow  # a subprocess (oscdump)
@pytest.mark.skipif(shutil.which("oscdump") is None, reason="liblo-tools (oscdump) not installed")
def test_vmc_bundle_reaches_liblo_oscdump():
    port = free_udp_port()
    process = subprocess.Popen(
        ["oscdump", "-L", str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(line) for line in process.stdout], daemon=True)
    reader.start()
    try:
        with UdpSender(port=port, name="probe") as probe:
            # oscdump prints nothing when ready: probe until it echoes.
            ready = False
            end = time.monotonic() + WAIT
            while not ready and time.monotonic() < end:
                probe.send(encode_blend_frame([], [], bundled=False)[0])
                try:
                    ready = "/VMC/Ext/Blend/Apply" in lines.get(timeout=0.2)
                except queue.Empty:
                    pass
            assert ready, "oscdump did not start listening"
            time.sleep(0.3)  # let any probe echoes still in flight arrive
            while not lines.empty():
                lines.get_nowait()
        names = ["A", "I", "JawOpen"]
        with UdpSender(port=port) as sender:
            sender.send_frame(encoded(VmcOutput(), names, [0.5, 0.25, 1.0]))
        got: list[str] = []
        end = time.monotonic() + WAIT
        while not any("/VMC/Ext/Blend/Apply" in g for g in got) and time.monotonic() < end:
            try:
                got.append(lines.get(timeout=0.2))
            except queue.Empty:
                pass
    finally:
        process.terminate()
        process.wait(WAIT)
    # "<timetag> <address> <types> <args...>"; one bundle: one shared timetag
    parsed = [line.split() for line in got]
    assert {fields[0] for fields in parsed} == {parsed[0][0]}
    assert [fields[1:] for fields in parsed] == [
        ["/VMC/Ext/Blend/Val", "sf", '"A"', "0.500000"],
        ["/VMC/Ext/Blend/Val", "sf", '"I"', "0.250000"],
        ["/VMC/Ext/Blend/Val", "sf", '"JawOpen"', "1.000000"],
        ["/VMC/Ext/Blend/Apply"],
    ]


# --- VRChat -------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(30)
@pytest.mark.parametrize("prefix", ["FT/v2/", ""])
def test_vrchat_parameters_reach_python_osc(prefix):
    dispatcher, received = recording_dispatcher()
    server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    try:
        retargeter = Retargeter(["JawOpen", "MouthFunnel", "MouthClose"], "vrchat")
        values = retargeter.apply(np.array([0.5, 0.25, 0.125]))
        with UdpSender(port=server.server_address[1]) as sender:
            sender.send_frame(encoded(VRChatOutput(prefix=prefix), retargeter.targets, values))
        pump(server, received, lambda r: len(r) == len(retargeter.targets))
    finally:
        server.server_close()
    got = dict((address, args[0]) for address, args in received)
    assert len(got) == len(retargeter.targets)
    assert got[f"/avatar/parameters/{prefix}JawOpen"] == 0.5
    assert got[f"/avatar/parameters/{prefix}LipFunnel"] == 0.25
    assert got[f"/avatar/parameters/{prefix}MouthClosed"] == 0.125


# --- Live Link ------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(30)
def test_livelink_packet_reaches_plain_socket(rng):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver:
        receiver.bind(("127.0.0.1", 0))
        receiver.settimeout(WAIT)
        values = Retargeter(ARKIT_NAMES, "arkit").apply(rng.random(52))
        with UdpSender(port=receiver.getsockname()[1]) as sender:
            assert sender.send_frame(encoded(LiveLinkOutput(subject="Face", fps=60), ARKIT_NAMES, values, t=10.5))
        packet, _ = receiver.recvfrom(2048)
    frame = decode_livelink(packet)
    assert (frame.subject, frame.device_id, frame.frame_number) == ("Face", "dam_live", 630)
    np.testing.assert_array_equal(frame.arkit, values.astype(np.float32))
    # independent parse of the same bytes
    assert packet[0] == 6
    (n,) = struct.unpack_from(">i", packet, 1)
    index = 5 + n
    (m,) = struct.unpack_from(">i", packet, index)
    assert packet[index + 4 : index + 4 + m] == b"Face"
    index += 4 + m
    assert struct.unpack_from(">ifiiB", packet, index) == (630, 0.0, 60, 1, 61)
    floats = struct.unpack_from(">61f", packet, index + 17)
    assert len(packet) == index + 17 + 61 * 4
    np.testing.assert_array_equal(np.float32(floats[:52]), values.astype(np.float32))
    assert floats[52:] == (0.0,) * 9


# --- errors never raise ------------------------------------------------------------


@pytest.mark.network
@pytest.mark.timeout(30)
def test_connection_refused_is_counted_not_raised():
    port = free_udp_port()  # nobody listens there now
    datagrams = encoded(VmcOutput(), ["A"], [0.5])
    with UdpSender(port=port) as sender:
        end = time.monotonic() + WAIT
        while sender.errors == 0 and time.monotonic() < end:
            sender.send_frame(datagrams)
            time.sleep(0.01)
        assert sender.error_counts["ECONNREFUSED"] >= 1
        assert sender.stats()["errors"] == sender.errors


@pytest.mark.network
def test_oversized_datagram_and_closed_sender_are_counted():
    sender = UdpSender(port=free_udp_port())
    assert sender.send(b"x" * 70000) is False
    assert sender.error_counts["EMSGSIZE"] == 1
    sender.close()
    sender.close()
    assert sender.send(b"abcd") is False
    assert sender.errors == 2 and sender.sent == 0


@pytest.fixture
def sink():
    """A bound UDP socket that receives (and ignores) whatever is sent."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver:
        receiver.bind(("127.0.0.1", 0))
        yield receiver.getsockname()[1]


@pytest.mark.network
def test_rate_limit_skips_frames_with_a_manual_clock(sink):
    clock = ManualClock(100.0)
    sender = UdpSender(port=sink, rate=30, clock=clock)
    due = []
    for _ in range(60):  # one second of 60 fps frames
        before = sender.frames
        sender.send_frame([b"abcd"])
        due.append(sender.frames - before)
        clock.advance(1 / 60)
    assert due == [1, 0] * 30
    assert sender.skipped == 30 and sender.sent == 30 and sender.errors == 0
    clock.advance(10.0)  # after a pause the limiter restarts instead of bursting
    assert sender.send_frame([b"abcd"])
    assert not sender.send_frame([b"abcd"])
    assert sender.skipped == 31
    sender.close()


@pytest.mark.network
def test_rate_limit_tolerates_jitter(sink):
    clock = ManualClock(100.0)
    sender = UdpSender(port=sink, rate=30, clock=clock)
    jitter = np.random.default_rng(1).uniform(-0.002, 0.002, 600)
    start = clock.now()
    for k in range(600):  # ten seconds of jittery 60 fps
        clock.set(start + k / 60 + jitter[k])
        sender.send_frame([b"abcd"])
    assert sender.frames == 300
    sender.close()


@pytest.mark.network
def test_no_rate_limit_sends_everything(sink):
    sender = UdpSender(port=sink)
    for _ in range(10):
        sender.send_frame([b"abcd", b"efgh"])
    assert sender.frames == 10 and sender.skipped == 0
    assert sender.sent == 20 and sender.bytes_sent == 80 and sender.errors == 0
    sender.close()


@pytest.mark.parametrize("kwargs", [{"port": 0}, {"port": 70000}, {"port": 9000, "rate": 0}])
def test_configuration_errors(kwargs):
    with pytest.raises(ConfigError):
        UdpSender(**kwargs)
