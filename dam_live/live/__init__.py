"""The live server: timed phonemes in, blend-shape frames out, in real time.

Layers (each module only uses those above it; :mod:`dam_live.wire` holds
the pure codecs):

- :mod:`~dam_live.live.clock` -- the Clock protocol (MonotonicClock,
  ManualClock for tests) and the fixed-rate frame schedule.
- :mod:`~dam_live.live.ratelimit` -- the token bucket (time as an argument).
- :mod:`~dam_live.live.config` -- the config file format and the command
  line's flags merged into it (pure).
- :mod:`~dam_live.live.outputs` -- outputs: frames in, payloads out (VMC,
  VRChat, Live Link, WebSocket, console); no sockets.
- :mod:`~dam_live.live.runner` -- the sans-I/O core: messages and "now" in,
  replies and ``(output, payload)`` pairs out.
- transports that only move bytes: :mod:`~dam_live.live.udp`,
  :mod:`~dam_live.live.websocket`, :mod:`~dam_live.live.inputs` (stdin, OSC).
- :mod:`~dam_live.live.server` -- the asyncio driver (LiveServer) and
  ``build_server(config, clock=...)``.
- :mod:`~dam_live.live.speaker` -- one utterance spoken through a server
  (``dam-live say``).
"""
