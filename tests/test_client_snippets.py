"""The Godot and Unity snippets in clients/ (neither engine runs here).

- Both scripts use dam_live's OSC addresses, ports and message type names
  (read from the sources and compared with dam_live's constants).
- The Unity C# parser (clients/unity/DamLiveOsc.cs, plain C#) is compiled
  with Mono's mcs and fed datagrams made by dam_live.wire.vmc; the
  MonoBehaviour (DamLiveVmcReceiver.cs) is compiled against a minimal stub of
  the few UnityEngine types it uses and driven by dam_live's VMC encoder and UdpSender on
  loopback. Skipped when mcs / mono are missing (apt-get install mono-mcs).
- The GDScript is not parsed or run: there is no Godot 4 here.
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from dam_live.live.websocket import DEFAULT_PORT
from dam_live.retarget import ARKIT_NAMES, arkit_name
from dam_live.wire import frames, osc, vmc

ROOT = Path(__file__).resolve().parents[1]
GODOT = ROOT / "clients" / "godot" / "dam_live_receiver.gd"
UNITY = ROOT / "clients" / "unity"
WAIT = 10.0


# -- names and constants -------------------------------------------------------------


def gd_constant(source: str, name: str) -> str:
    found = re.search(rf'^const {name} := "([^"]*)"', source, re.M)
    assert found, f"const {name} not found"
    return found.group(1)


def test_godot_script_uses_dam_live_addresses_and_ports():
    source = GODOT.read_text()
    assert source.startswith("## dam_live for Godot 4")
    assert gd_constant(source, "BLEND_VAL_ADDRESS") == vmc.BLEND_VAL_ADDRESS
    assert gd_constant(source, "BLEND_APPLY_ADDRESS") == vmc.BLEND_APPLY_ADDRESS
    assert re.search(rf"^@export var vmc_port: int = {vmc.MARIONETTE_PORT}$", source, re.M)
    assert re.search(rf'^@export var websocket_url: String = "ws://127\.0\.0\.1:{DEFAULT_PORT}/"$', source, re.M)
    assert re.search(rf"^const MAX_BUNDLE_DEPTH := {osc.MAX_BUNDLE_DEPTH}$", source, re.M)
    # The JSON message types it reads and sends.
    for kind in (frames.FRAME_TYPE, "frames", frames.HELLO_TYPE):
        assert f'"{kind}"' in source
    assert 'b.slice(offset, offset + 7).get_string_from_ascii() != "#bundle"' in source
    assert osc.BUNDLE_TAG == b"#bundle\x00"
    # Godot 4 API (not Godot 3's): typed exports, WebSocketPeer, MeshInstance3D.
    for api in ("@export var mesh: MeshInstance3D", "WebSocketPeer.new()", "find_blend_shape_by_name",
                "set_blend_shape_value", "PacketPeerUDP.new()"):  # fmt: skip
        assert api in source


def test_unity_script_uses_dam_live_addresses_and_ports():
    source = (UNITY / "DamLiveOsc.cs").read_text()
    assert f'BlendValAddress = "{vmc.BLEND_VAL_ADDRESS}"' in source
    assert f'BlendApplyAddress = "{vmc.BLEND_APPLY_ADDRESS}"' in source
    assert f"MarionettePort = {vmc.MARIONETTE_PORT}" in source
    assert f"PerformerPort = {vmc.PERFORMER_PORT}" in source
    assert f"MaxBundleDepth = {osc.MAX_BUNDLE_DEPTH}" in source
    receiver = (UNITY / "DamLiveVmcReceiver.cs").read_text()
    assert "public int Port = Osc.MarionettePort;" in receiver
    assert "SetBlendShapeWeight" in receiver and "GetBlendShapeIndex" in receiver


def test_readmes_say_the_snippets_were_not_run_in_the_engines():
    for folder in ("godot", "unity"):
        text = (ROOT / "clients" / folder / "README.md").read_text()
        assert "not been run in" in text


# -- the C# code, compiled with Mono --------------------------------------------------------

needs_mono = pytest.mark.skipif(
    not (shutil.which("mcs") and shutil.which("mono")),
    reason="Mono's mcs / mono not installed (apt-get install mono-mcs mono-runtime)",
)

PARSER_HARNESS = r"""
using System;
using System.Linq;
using System.Globalization;
using DamLive;

public static class Harness
{
    static byte[] Hex(string s)
    {
        var b = new byte[s.Length / 2];
        for (int i = 0; i < b.Length; i++) b[i] = Convert.ToByte(s.Substring(2 * i, 2), 16);
        return b;
    }

    public static void Main()
    {
        var assembler = new VmcFrameAssembler { MaxNames = 64 };
        string line;
        while ((line = Console.ReadLine()) != null)
        {
            if (line.StartsWith("key "))
            {
                Console.WriteLine(Key(line.Substring(4)));
                continue;
            }
            var data = Hex(line.Trim());
            var frame = assembler.Feed(data, data.Length);
            if (frame == null) { Console.WriteLine("-"); continue; }
            Console.WriteLine(string.Join(";", frame.Select(p => p.Key + "=" + p.Value.ToString("R", CultureInfo.InvariantCulture))));
        }
        Console.WriteLine("stats " + assembler.Datagrams + " " + assembler.Frames + " " + assembler.Malformed + " " + assembler.BadValues);
    }

    static string Key(string name)
    {
        var method = typeof(DamLiveVmcReceiver).GetMethod("Key",
            System.Reflection.BindingFlags.NonPublic | System.Reflection.BindingFlags.Static);
        return (string)method.Invoke(null, new object[] { name });
    }
}
"""

UNITY_STUB = r"""
// The few UnityEngine types DamLiveVmcReceiver uses, for compiling it outside Unity.
using System.Collections.Generic;
namespace UnityEngine
{
    public class Object { }
    public class Component : Object { }
    public class Behaviour : Component { }
    public class MonoBehaviour : Behaviour { }
    public class TooltipAttribute : System.Attribute { public TooltipAttribute(string text) { } }
    public class Mesh
    {
        public List<string> Names = new List<string>();
        public int blendShapeCount { get { return Names.Count; } }
        public int GetBlendShapeIndex(string name) { return Names.IndexOf(name); }
        public string GetBlendShapeName(int index) { return Names[index]; }
    }
    public class SkinnedMeshRenderer : Component
    {
        public Mesh sharedMesh;
        public Dictionary<int, float> Weights = new Dictionary<int, float>();
        public void SetBlendShapeWeight(int index, float value) { Weights[index] = value; }
    }
    public static class Mathf { public static float Clamp01(float v) { return v < 0f ? 0f : v > 1f ? 1f : v; } }
}
"""

RECEIVER_HARNESS = r"""
using System;
using System.Linq;
using System.Reflection;
using System.Globalization;
using UnityEngine;
using DamLive;

public static class Harness
{
    public static void Main(string[] args)
    {
        var mesh = new Mesh();
        mesh.Names.AddRange(new[] { "Basis", "jawOpen", "mouthSmile_L", "MouthClose" });
        var face = new SkinnedMeshRenderer { sharedMesh = mesh };
        var receiver = new DamLiveVmcReceiver { Face = face, Port = int.Parse(args[0]) };
        var flags = BindingFlags.NonPublic | BindingFlags.Instance;
        typeof(DamLiveVmcReceiver).GetMethod("OnEnable", flags).Invoke(receiver, null);
        Console.WriteLine("ready");
        Console.Out.Flush();
        var update = typeof(DamLiveVmcReceiver).GetMethod("Update", flags);
        var deadline = DateTime.UtcNow.AddSeconds(10);
        while (face.Weights.Count < 3 && DateTime.UtcNow < deadline)
        {
            update.Invoke(receiver, null);
            System.Threading.Thread.Sleep(10);
        }
        typeof(DamLiveVmcReceiver).GetMethod("OnDisable", flags).Invoke(receiver, null);
        Console.WriteLine(string.Join(";", face.Weights.OrderBy(p => p.Key).Select(
            p => mesh.Names[p.Key] + "=" + p.Value.ToString("R", CultureInfo.InvariantCulture))));
    }
}
"""


def compile_cs(tmp_path: Path, name: str, sources: dict[str, str], files: list[Path]) -> Path:
    paths = list(files)
    for filename, text in sources.items():
        path = tmp_path / filename
        path.write_text(text)
        paths.append(path)
    exe = tmp_path / f"{name}.exe"
    result = subprocess.run(
        ["mcs", "-nologo", "-warnaserror-", f"-out:{exe}", *map(str, paths)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return exe


@pytest.fixture(scope="module")
def parser_exe(tmp_path_factory):
    if not (shutil.which("mcs") and shutil.which("mono")):
        pytest.skip("Mono's mcs / mono not installed (apt-get install mono-mcs mono-runtime)")
    tmp = tmp_path_factory.mktemp("unity")
    return compile_cs(
        tmp, "parser", {"Harness.cs": PARSER_HARNESS, "UnityStub.cs": UNITY_STUB},
        [UNITY / "DamLiveOsc.cs", UNITY / "DamLiveVmcReceiver.cs"],
    )  # fmt: skip


def run_parser(exe: Path, lines: list[str]) -> list[str]:
    result = subprocess.run(
        ["mono", str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()


def parse_frame(line: str) -> dict[str, float]:
    """name=value;... as printed by the harness (C# float32, shortest round-trip text)."""
    return {name: float(np.float32(value)) for name, value in (item.split("=") for item in line.split(";"))}


def f32(values) -> list[float]:
    return np.asarray(values, dtype=np.float32).astype(np.float64).tolist()


@needs_mono
def test_csharp_parser_reassembles_dam_live_vmc_frames(parser_exe, rng):
    values = rng.uniform(0, 1, len(ARKIT_NAMES))
    bundled = vmc.encode_blend_frame(ARKIT_NAMES, values)  # split over several bundles
    unbundled = vmc.encode_blend_frame(ARKIT_NAMES[:5], values[:5], bundled=False)
    vector = "2f564d432f4578742f426c656e642f56616c00002c736600410000003f000000"  # protocols.md: "A" 0.5
    apply = vmc.APPLY_MESSAGE.hex()
    nested = osc.encode_bundle([osc.encode_bundle([vmc.encode_blend_value("JawOpen", 0.25)]), vmc.APPLY_MESSAGE])
    lines = [d.hex() for d in bundled] + [d.hex() for d in unbundled] + [vector, apply, nested.hex()]
    out = run_parser(parser_exe, lines)
    n = len(bundled)
    assert out[: n - 1] == ["-"] * (n - 1)
    assert parse_frame(out[n - 1]) == dict(zip(ARKIT_NAMES, f32(values)))
    assert out[n : n + 5] == ["-"] * 5
    assert parse_frame(out[n + 5]) == dict(zip(ARKIT_NAMES[:5], f32(values[:5])))
    assert out[n + 6 :] == ["-", "A=0.5", "JawOpen=0.25", f"stats {len(lines)} 4 0 0"]


@needs_mono
def test_csharp_parser_counts_malformed_datagrams(parser_exe):
    deep = osc.encode_message("/a", ())
    for _ in range(osc.MAX_BUNDLE_DEPTH + 1):
        deep = osc.encode_bundle([deep])
    bad = [
        b"garbage!",  # no NUL in the address
        b"/a\x00\x00,ff\x00" + b"\x00" * 5,  # ends inside an argument
        b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00\x00\x64",  # element does not fit
        deep,
        b"/a\x00\x00,q\x00\x00",  # unknown type tag
    ]
    values = [
        osc.encode_message(vmc.BLEND_VAL_ADDRESS, ("A", float("nan")), types="sf"),
        osc.encode_message(vmc.BLEND_VAL_ADDRESS, ("A", 1), types="si"),
        vmc.APPLY_MESSAGE,
    ]
    out = run_parser(parser_exe, [d.hex() for d in bad + values])
    assert out == ["-"] * len(bad) + ["-", "-", "", f"stats {len(bad) + 3} 1 {len(bad)} 2"]


@needs_mono
def test_csharp_name_key_matches_dam_live_normalisation(parser_exe):
    spellings = ["jawOpen", "JawOpen", "mouthSmile_L", "MouthSmile.R", "mouth_smile_left",
                 "blendShape1.jawOpen", "eyeBlink_R", "mouth-funnel"]  # fmt: skip
    out = run_parser(parser_exe, [f"key {name}" for name in spellings])
    assert out[:-1] == [arkit_name(name).lower() for name in spellings]


@needs_mono
@pytest.mark.network
def test_unity_receiver_drives_blend_shapes_from_dam_live_vmc_sender(tmp_path):
    from dam_live.live.udp import UdpSender

    exe = compile_cs(
        tmp_path, "receiver", {"Harness.cs": RECEIVER_HARNESS, "UnityStub.cs": UNITY_STUB},
        [UNITY / "DamLiveOsc.cs", UNITY / "DamLiveVmcReceiver.cs"],
    )  # fmt: skip
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = subprocess.Popen(["mono", str(exe), str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "ready"
        names = ("JawOpen", "MouthSmileLeft", "MouthClose", "NotOnTheMesh")
        encoder = vmc.VmcBlendEncoder(names)
        sender = UdpSender(host="127.0.0.1", port=port, name="vmc")
        deadline = time.monotonic() + WAIT
        while process.poll() is None and time.monotonic() < deadline:
            sender.send_frame(encoder.encode([0.5, 0.25, 1.0, 0.75]))
            time.sleep(0.02)
        sender.close()
        out, _ = process.communicate(timeout=WAIT)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    # Unity weights are 0-100; names matched across spellings.
    assert parse_frame(out.strip()) == {"jawOpen": 50.0, "mouthSmile_L": 25.0, "MouthClose": 100.0}
