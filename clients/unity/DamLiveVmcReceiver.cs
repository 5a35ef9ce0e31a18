// dam_live for Unity: receive VMC blend shapes over UDP and drive a
// SkinnedMeshRenderer's blend shapes.
//
// Put DamLiveOsc.cs and this file in Assets/, add this component to a
// GameObject, drag the face's SkinnedMeshRenderer into "Face", and run
//
//     dam-live serve --vmc 127.0.0.1:39539        (or dam-live say "Hi" --vmc 127.0.0.1:39539)
//
// Names are matched to the mesh's blend shapes exactly, then ignoring case,
// "_L"/"_R" suffixes and a namespace prefix ("blendShape1.jawOpen"), so
// ARKit names drive a "Perfect Sync" rig in any spelling. VMC weights are
// 0-1; Unity's are 0-100 (Scale).

using System.Collections.Generic;
using System.Net;
using System.Net.Sockets;
using System.Threading;
using UnityEngine;

namespace DamLive
{
    public class DamLiveVmcReceiver : MonoBehaviour
    {
        [Tooltip("The mesh whose blend shapes are driven")]
        public SkinnedMeshRenderer Face;
        [Tooltip("UDP port to listen on (VMC Marionette port: 39539)")]
        public int Port = Osc.MarionettePort;
        [Tooltip("Listen on all interfaces (LAN senders) instead of loopback only")]
        public bool ListenOnAllInterfaces = false;
        [Tooltip("Unity blend shape weight for a VMC value of 1")]
        public float Scale = 100f;

        UdpClient udp;
        Thread thread;
        volatile bool running;
        readonly object gate = new object();
        Dictionary<string, float> latest; // written by the thread, taken by Update
        readonly Dictionary<string, int> indexCache = new Dictionary<string, int>();
        readonly VmcFrameAssembler assembler = new VmcFrameAssembler();

        void OnEnable()
        {
            var address = ListenOnAllInterfaces ? IPAddress.Any : IPAddress.Loopback;
            udp = new UdpClient(new IPEndPoint(address, Port));
            running = true;
            thread = new Thread(Receive) { IsBackground = true, Name = "dam_live VMC" };
            thread.Start();
        }

        void OnDisable()
        {
            running = false;
            udp?.Close(); // unblocks Receive
            thread?.Join(500);
            udp = null;
            thread = null;
        }

        void Receive()
        {
            var from = new IPEndPoint(IPAddress.Any, 0);
            while (running)
            {
                byte[] data;
                try
                {
                    data = udp.Receive(ref from);
                }
                catch (SocketException) { continue; }
                catch (System.ObjectDisposedException) { return; }
                var frame = assembler.Feed(data, data.Length);
                if (frame != null)
                    lock (gate) latest = frame; // only the newest frame is kept
            }
        }

        void Update()
        {
            Dictionary<string, float> frame;
            lock (gate)
            {
                frame = latest;
                latest = null;
            }
            if (frame == null || Face == null || Face.sharedMesh == null) return;
            foreach (var pair in frame)
            {
                int index = BlendShapeIndex(pair.Key);
                if (index >= 0) Face.SetBlendShapeWeight(index, Mathf.Clamp01(pair.Value) * Scale);
            }
        }

        int BlendShapeIndex(string name)
        {
            if (indexCache.TryGetValue(name, out int cached)) return cached;
            var mesh = Face.sharedMesh;
            int index = mesh.GetBlendShapeIndex(name);
            if (index < 0)
            {
                string key = Key(name);
                for (int i = 0; i < mesh.blendShapeCount; i++)
                    if (Key(mesh.GetBlendShapeName(i)) == key) { index = i; break; }
            }
            indexCache[name] = index;
            return index;
        }

        // "blendShape1.mouthSmile_L" -> "mouthsmileleft": the spelling-free key.
        static string Key(string name)
        {
            string text = name.Trim();
            int dot = text.LastIndexOf('.');
            if (dot >= 0 && text.Length - dot - 1 > 1) text = text.Substring(dot + 1);
            string key = text.ToLowerInvariant().Replace('-', '_').Replace(' ', '_').Replace('.', '_');
            if (key.EndsWith("_l")) key = key.Substring(0, key.Length - 2) + "left";
            else if (key.EndsWith("_r")) key = key.Substring(0, key.Length - 2) + "right";
            return key.Replace("_", "");
        }
    }
}
