// dam_live for Unity: OSC 1.0 / VMC blend-shape parsing, plain C# (no UnityEngine).
//
// Kept apart from the MonoBehaviour (DamLiveVmcReceiver.cs) so it compiles
// and runs outside Unity: dam_live's tests build it with Mono's mcs and feed
// it datagrams made by dam_live.wire.vmc.
//
// VMC blend shapes: one "/VMC/Ext/Blend/Val" (string name, float value) per
// shape, then "/VMC/Ext/Blend/Apply"; senders put them in bundles ("#bundle",
// 8-byte time tag, elements each prefixed by an int32 size), possibly split
// over several datagrams with Apply in the last. Numbers are big-endian.

using System;
using System.Collections.Generic;
using System.Text;

namespace DamLive
{
    /// <summary>Malformed OSC data.</summary>
    public class OscParseException : Exception
    {
        public OscParseException(string message) : base(message) { }
    }

    public struct OscMessage
    {
        public string Address;
        public object[] Args; // string, int, float, long, double, byte[], bool or null
    }

    public static class Osc
    {
        public const string BlendValAddress = "/VMC/Ext/Blend/Val";
        public const string BlendApplyAddress = "/VMC/Ext/Blend/Apply";
        public const int MarionettePort = 39539;
        public const int PerformerPort = 39540;
        public const int MaxBundleDepth = 8;

        /// <summary>The messages of one datagram, bundles flattened in order.</summary>
        public static List<OscMessage> ParsePacket(byte[] data, int offset, int length)
        {
            var output = new List<OscMessage>();
            Parse(data, offset, length, 0, output);
            return output;
        }

        static void Parse(byte[] data, int offset, int length, int depth, List<OscMessage> output)
        {
            if (length > 0 && data[offset] == (byte)'#')
            {
                if (length < 16 || Encoding.ASCII.GetString(data, offset, 8) != "#bundle\0")
                    throw new OscParseException("malformed OSC bundle header");
                if (depth >= MaxBundleDepth)
                    throw new OscParseException("OSC bundles nested too deeply");
                int at = offset + 16, end = offset + length;
                while (at < end)
                {
                    if (at + 4 > end) throw new OscParseException("OSC bundle ends inside an element size");
                    int size = ReadInt32(data, at);
                    if (size <= 0 || size % 4 != 0 || size > end - at - 4)
                        throw new OscParseException("OSC bundle element does not fit");
                    Parse(data, at + 4, size, depth + 1, output);
                    at += 4 + size;
                }
                return;
            }
            if (length == 0 || length % 4 != 0)
                throw new OscParseException("an OSC message is a non-empty multiple of 4 bytes");
            output.Add(ParseMessage(data, offset, length));
        }

        static OscMessage ParseMessage(byte[] data, int offset, int length)
        {
            int end = offset + length;
            int at = offset;
            string address = ReadString(data, ref at, end);
            if (!address.StartsWith("/")) throw new OscParseException("OSC address must start with '/'");
            var args = new List<object>();
            if (at < end)
            {
                string tags = ReadString(data, ref at, end);
                if (!tags.StartsWith(",")) throw new OscParseException("OSC type tags must start with ','");
                for (int i = 1; i < tags.Length; i++)
                {
                    char tag = tags[i];
                    switch (tag)
                    {
                        case 'i': Need(at, 4, end); args.Add(ReadInt32(data, at)); at += 4; break;
                        case 'f': Need(at, 4, end); args.Add(ReadFloat(data, at)); at += 4; break;
                        case 'h': Need(at, 8, end); args.Add(ReadInt64(data, at)); at += 8; break;
                        case 'd': Need(at, 8, end); args.Add(BitConverter.Int64BitsToDouble(ReadInt64(data, at))); at += 8; break;
                        case 's': args.Add(ReadString(data, ref at, end)); break;
                        case 'b':
                            Need(at, 4, end);
                            int size = ReadInt32(data, at);
                            if (size < 0 || size > end - at - 4) throw new OscParseException("OSC blob size runs past the message");
                            var blob = new byte[size];
                            Array.Copy(data, at + 4, blob, 0, size);
                            args.Add(blob);
                            at += 4 + ((size + 3) & ~3);
                            break;
                        case 'T': args.Add(true); break;
                        case 'F': args.Add(false); break;
                        case 'N': args.Add(null); break;
                        default: throw new OscParseException("unsupported OSC type tag '" + tag + "'");
                    }
                    if (at > end) throw new OscParseException("OSC message ends inside its padding");
                }
            }
            return new OscMessage { Address = address, Args = args.ToArray() };
        }

        static void Need(int at, int count, int end)
        {
            if (at + count > end) throw new OscParseException("OSC message ends inside an argument");
        }

        static string ReadString(byte[] data, ref int at, int end)
        {
            int nul = Array.IndexOf(data, (byte)0, at, end - at);
            if (nul < 0) throw new OscParseException("OSC string without a terminating NUL");
            string text = Encoding.UTF8.GetString(data, at, nul - at);
            at = at + ((nul - at + 4) & ~3); // NUL-terminated, padded to 4 bytes
            return text;
        }

        static int ReadInt32(byte[] d, int at)
        {
            return (d[at] << 24) | (d[at + 1] << 16) | (d[at + 2] << 8) | d[at + 3];
        }

        static long ReadInt64(byte[] d, int at)
        {
            return ((long)(uint)ReadInt32(d, at) << 32) | (uint)ReadInt32(d, at + 4);
        }

        static float ReadFloat(byte[] d, int at)
        {
            return BitConverter.ToSingle(BitConverter.GetBytes(ReadInt32(d, at)), 0);
        }
    }

    /// <summary>
    /// Collects /VMC/Ext/Blend/Val values over any number of datagrams and
    /// hands out the frame at each /VMC/Ext/Blend/Apply. Malformed datagrams
    /// and bad values are counted and skipped.
    /// </summary>
    public class VmcFrameAssembler
    {
        public int MaxNames = 1024; // bounds memory if Apply never comes
        public int Datagrams, Frames, Malformed, BadValues;
        Dictionary<string, float> pending = new Dictionary<string, float>();

        /// <summary>Feed one datagram; returns the frame (name -> value) if it held an Apply, else null.</summary>
        public Dictionary<string, float> Feed(byte[] data, int length)
        {
            Datagrams++;
            List<OscMessage> messages;
            try
            {
                messages = Osc.ParsePacket(data, 0, length);
            }
            catch (OscParseException)
            {
                Malformed++;
                return null;
            }
            Dictionary<string, float> frame = null;
            foreach (var message in messages)
            {
                if (message.Address == Osc.BlendValAddress)
                {
                    if (message.Args.Length == 2 && message.Args[0] is string && message.Args[1] is float
                        && !float.IsNaN((float)message.Args[1]) && !float.IsInfinity((float)message.Args[1])
                        && (pending.ContainsKey((string)message.Args[0]) || pending.Count < MaxNames))
                        pending[(string)message.Args[0]] = (float)message.Args[1];
                    else
                        BadValues++;
                }
                else if (message.Address == Osc.BlendApplyAddress)
                {
                    frame = pending;
                    pending = new Dictionary<string, float>();
                    Frames++;
                }
            }
            return frame;
        }
    }
}
