// dam_live WebSocket client: connection, reconnection and message decoding.
//
// No DOM and no drawing here (see face.js and main.js), so the decoders can
// be called from tests. The wire format is the one of dam_live.wire.frames
// (JSON "frame" / "frames" / "channels" / "welcome" / "error" messages and
// the binary "DAMF" frame) plus the "audio" message described in README.md.

export const ARKIT_NAMES = Object.freeze([
  "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
  "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
  "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
  "JawLeft", "JawRight", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthLeft",
  "MouthRight", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
  "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
  "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
  "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
  "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft",
  "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft",
  "NoseSneerRight", "TongueOut",
]);

const ARKIT_BY_KEY = new Map(ARKIT_NAMES.map((n) => [n.toLowerCase(), n]));

// VRM lip shapes (0.x and 1.0 names) shown as ARKit mouth poses, for servers
// retargeted to a VRM rig (dam-live serve --retarget vrm0 / vrm1).
const VRM_POSES = {
  a: { JawOpen: 0.9 },
  i: { JawOpen: 0.25, MouthStretchLeft: 0.6, MouthStretchRight: 0.6, MouthSmileLeft: 0.25, MouthSmileRight: 0.25 },
  u: { JawOpen: 0.2, MouthPucker: 0.9, MouthFunnel: 0.3 },
  e: { JawOpen: 0.45, MouthStretchLeft: 0.5, MouthStretchRight: 0.5 },
  o: { JawOpen: 0.5, MouthFunnel: 0.9 },
};
const VRM_KEYS = { a: "a", i: "i", u: "u", e: "e", o: "o", aa: "a", ih: "i", ou: "u", ee: "e", oh: "o" };

/** Frame messages (and audio) larger than this many characters are dropped. */
export const MAX_MESSAGE_CHARS = 8 * 1024 * 1024;
export const BINARY_MAGIC = "DAMF";
export const BINARY_VERSION = 1;
export const BINARY_HEADER_SIZE = 20;

/**
 * The PascalCase ARKit name for a spelling of it, or null.
 *
 * Same rules as dam_live.retarget.normalize_arkit_name: "jawOpen",
 * "JawOpen", "mouthSmile_L", "MouthSmile.R", "mouth_smile_left" and
 * "blendShape1.jawOpen" are recognised.
 */
export function normalizeArkitName(name) {
  if (typeof name !== "string") return null;
  let text = name.trim();
  const dot = text.lastIndexOf(".");
  if (dot >= 0 && text.length - dot - 1 > 1) text = text.slice(dot + 1);
  let key = text.toLowerCase().replace(/[-. ]/g, "_");
  if (key.endsWith("_l")) key = key.slice(0, -2) + "left";
  else if (key.endsWith("_r")) key = key.slice(0, -2) + "right";
  return ARKIT_BY_KEY.get(key.replace(/_/g, "")) || null;
}

/**
 * ARKit weights (PascalCase names) from a received weights object.
 *
 * ARKit names in any spelling are normalised; VRM lip shapes (A I U E O,
 * aa ih ou ee oh) are turned into mouth poses; other names are ignored.
 * Non-finite values are ignored.
 *
 * @param {Object<string, number>} weights
 * @returns {Object<string, number>}
 */
export function toArkitWeights(weights) {
  const out = {};
  for (const [name, value] of Object.entries(weights)) {
    if (typeof value !== "number" || !Number.isFinite(value)) continue;
    const arkit = normalizeArkitName(name);
    if (arkit) {
      out[arkit] = value;
      continue;
    }
    const vrm = VRM_KEYS[name.trim().toLowerCase()];
    if (vrm && name.length <= 2) {
      for (const [target, k] of Object.entries(VRM_POSES[vrm])) {
        out[target] = Math.min(1, (out[target] || 0) + k * value);
      }
    }
  }
  return out;
}

/**
 * Decode a binary "DAMF" frame (see dam_live.wire.frames).
 *
 * @param {ArrayBuffer} buffer
 * @returns {{seq:number, t:number, flags:number, values:Float32Array}}
 * @throws {Error} on a wrong magic, version or length.
 */
export function decodeBinaryFrame(buffer) {
  if (!(buffer instanceof ArrayBuffer)) throw new Error("binary frame: expected an ArrayBuffer");
  if (buffer.byteLength < BINARY_HEADER_SIZE) {
    throw new Error(`binary frame is ${buffer.byteLength} bytes, shorter than its header`);
  }
  const view = new DataView(buffer);
  const magic = String.fromCharCode(view.getUint8(0), view.getUint8(1), view.getUint8(2), view.getUint8(3));
  if (magic !== BINARY_MAGIC) throw new Error(`binary frame magic is ${JSON.stringify(magic)}`);
  const version = view.getUint8(4);
  if (version !== BINARY_VERSION) throw new Error(`binary frame version ${version} is not supported`);
  const flags = view.getUint8(5);
  const count = view.getUint16(6, true);
  if (buffer.byteLength !== BINARY_HEADER_SIZE + 4 * count) {
    throw new Error(`binary frame is ${buffer.byteLength} bytes, expected ${BINARY_HEADER_SIZE + 4 * count}`);
  }
  return {
    seq: view.getUint32(8, true),
    t: view.getFloat64(12, true),
    flags,
    values: new Float32Array(buffer.slice(BINARY_HEADER_SIZE)),
  };
}

/**
 * Decode the samples of an "audio" message.
 *
 * @param {{rate:number, channels?:number, encoding?:string, data:string}} message
 *   data is base64 of interleaved little-endian samples: "pcm_s16le"
 *   (default) or "f32le".
 * @returns {{rate:number, channels:Float32Array[]}} one array per channel.
 * @throws {Error} for a bad rate, channel count, encoding or length.
 */
export function decodeAudio(message) {
  const rate = message.rate;
  const channels = message.channels === undefined ? 1 : message.channels;
  const encoding = message.encoding === undefined ? "pcm_s16le" : message.encoding;
  if (!Number.isInteger(rate) || rate < 3000 || rate > 384000) throw new Error(`audio: bad rate ${rate}`);
  if (!Number.isInteger(channels) || channels < 1 || channels > 8) throw new Error(`audio: bad channel count ${channels}`);
  const width = { pcm_s16le: 2, f32le: 4 }[encoding];
  if (!width) throw new Error(`audio: unsupported encoding ${JSON.stringify(encoding)}`);
  if (typeof message.data !== "string") throw new Error("audio: data must be a base64 string");
  let binary;
  try {
    binary = atob(message.data);
  } catch (error) {
    throw new Error("audio: data is not base64");
  }
  if (binary.length % (width * channels) !== 0) {
    throw new Error(`audio: ${binary.length} bytes is not a whole number of ${channels}-channel ${encoding} frames`);
  }
  const bytes = new Uint8Array(binary.length);
  for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
  const view = new DataView(bytes.buffer);
  const frames = binary.length / (width * channels);
  const out = Array.from({ length: channels }, () => new Float32Array(frames));
  for (let f = 0; f < frames; f++) {
    for (let c = 0; c < channels; c++) {
      const at = (f * channels + c) * width;
      const v = width === 2 ? view.getInt16(at, true) / 32768 : view.getFloat32(at, true);
      out[c][f] = Number.isFinite(v) ? v : 0;
    }
  }
  return { rate, channels: out };
}

/**
 * Connects to `dam-live serve`, keeps connecting with exponential backoff,
 * and decodes what the server sends.
 *
 * States ("state" event, `client.state`): "idle" (not started),
 * "connecting", "authenticating" (socket open, waiting for welcome),
 * "connected", "reconnecting" (waiting before the next attempt),
 * "unauthorized" (the server refused the token: no more attempts) and
 * "closed" (stop() was called).
 *
 * Events (CustomEvent, payload in `detail`): "state" {state, previous},
 * "frame" {stream, t, seq, weights} (weights as sent, not normalised),
 * "audio" (the audio message object), "message" (any other JSON object),
 * "protocol-error" {message} for what could not be decoded.
 */
export class DamLiveClient extends EventTarget {
  /**
   * @param {string} url ws:// or wss:// URL of the server.
   * @param {Object} [options]
   * @param {string} [options.token] sent in a hello message after connecting.
   * @param {string} [options.stream] only frames of this stream (default: any).
   * @param {"json"|"binary"} [options.format="json"] frame payload to ask for.
   * @param {number} [options.minDelay=250] first reconnection delay, ms.
   * @param {number} [options.maxDelay=5000] longest reconnection delay, ms.
   * @param {number} [options.connectTimeout=5000] ms before an attempt is abandoned.
   * @param {Function} [options.WebSocket=globalThis.WebSocket]
   */
  constructor(url, options = {}) {
    super();
    this.url = url;
    this.token = options.token || null;
    this.stream = options.stream || null;
    this.format = options.format === "binary" ? "binary" : "json";
    this.minDelay = options.minDelay ?? 250;
    this.maxDelay = options.maxDelay ?? 5000;
    this.connectTimeout = options.connectTimeout ?? 5000;
    this.WebSocket = options.WebSocket || globalThis.WebSocket;
    this.state = "idle";
    this.channels = null; // names of binary frame values
    this.channelsStream = null;
    this.attempt = 0;
    this.lastError = null;
    this.clientId = null;
    this.counters = { connects: 0, reconnects: 0, frames: 0, messages: 0, audio: 0, errors: 0, dropped: 0 };
    this._ws = null;
    this._timer = null;
    this._connectTimer = null;
    this._everConnected = false;
  }

  /** Start connecting (again after stop()). */
  start() {
    if (this.state !== "idle" && this.state !== "closed" && this.state !== "unauthorized") return;
    this.attempt = 0;
    this._connect();
  }

  /** Close the connection and stop reconnecting. */
  stop() {
    clearTimeout(this._timer);
    clearTimeout(this._connectTimer);
    this._timer = this._connectTimer = null;
    const ws = this._ws;
    this._ws = null;
    if (ws) {
      ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
      try { ws.close(1000, "client stopped"); } catch (error) { /* already closed */ }
    }
    this._setState("closed");
  }

  /** Send one JSON message (object); false if not connected. */
  send(message) {
    if (!this._ws || this._ws.readyState !== 1) return false;
    this._ws.send(typeof message === "string" ? message : JSON.stringify(message));
    return true;
  }

  _setState(state) {
    if (state === this.state) return;
    const previous = this.state;
    this.state = state;
    this.dispatchEvent(new CustomEvent("state", { detail: { state, previous } }));
  }

  _connect() {
    clearTimeout(this._timer);
    this._timer = null;
    this._setState("connecting");
    let ws;
    try {
      ws = new this.WebSocket(this.url);
    } catch (error) {
      // A malformed URL: retrying cannot help.
      this.lastError = String(error.message || error);
      this.counters.errors++;
      this._setState("closed");
      return;
    }
    ws.binaryType = "arraybuffer";
    this._ws = ws;
    this._connectTimer = setTimeout(() => {
      if (this._ws === ws && ws.readyState !== 1) {
        this.lastError = "connection attempt timed out";
        ws.close();
        this._closed(ws, 4000, "timeout");
      }
    }, this.connectTimeout);
    ws.onopen = () => {
      clearTimeout(this._connectTimer);
      this._setState("authenticating");
      const hello = { type: "hello", format: this.format };
      if (this.token) hello.token = this.token;
      ws.send(JSON.stringify(hello));
    };
    ws.onmessage = (event) => this._onMessage(event.data);
    ws.onerror = () => {
      this.lastError = `could not talk to ${this.url}`;
    };
    ws.onclose = (event) => this._closed(ws, event.code, event.reason);
  }

  _closed(ws, code, reason) {
    if (this._ws !== ws) return; // an old socket
    clearTimeout(this._connectTimer);
    ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
    this._ws = null;
    this.channels = null;
    if (code === 1008 && /unauthori[sz]ed/.test(reason || "")) {
      this.lastError = "the server refused the token";
      this._setState("unauthorized");
      return;
    }
    const delay = Math.min(this.maxDelay, this.minDelay * 2 ** this.attempt) * (0.8 + 0.4 * Math.random());
    this.attempt++;
    this._setState("reconnecting");
    this.nextAttemptAt = Date.now() + delay;
    this._timer = setTimeout(() => {
      this.counters.reconnects++;
      this._connect();
    }, delay);
  }

  _connected() {
    if (this.state === "connected") return;
    this.attempt = 0;
    this.counters.connects++;
    this._everConnected = true;
    this._setState("connected");
  }

  _protocolError(message) {
    this.counters.errors++;
    this.lastError = message;
    this.dispatchEvent(new CustomEvent("protocol-error", { detail: { message } }));
  }

  _onMessage(data) {
    if (data instanceof ArrayBuffer) {
      this._onBinary(data);
      return;
    }
    if (typeof data !== "string" || data.length > MAX_MESSAGE_CHARS) {
      this.counters.dropped++;
      return;
    }
    let message;
    try {
      message = JSON.parse(data);
    } catch (error) {
      this._protocolError("a message that is not JSON");
      return;
    }
    if (message === null || typeof message !== "object" || Array.isArray(message)) {
      this._protocolError("a message that is not a JSON object");
      return;
    }
    this.counters.messages++;
    switch (message.type) {
      case "frame":
        this._connected();
        this._onFrame(message);
        break;
      case "frames":
        this._connected();
        if (Array.isArray(message.frames)) {
          const frame = message.frames.find((f) => f && (this.stream === null || f.stream === this.stream));
          if (frame) this._onFrame(frame);
        }
        break;
      case "welcome":
        this.clientId = message.client ?? null;
        this._connected();
        break;
      case "channels":
        if (Array.isArray(message.channels) && message.channels.every((c) => typeof c === "string")) {
          this.channels = message.channels;
          this.channelsStream = typeof message.stream === "string" ? message.stream : null;
        } else {
          this._protocolError("a channels message without a list of names");
        }
        break;
      case "audio":
        if (this.stream !== null && message.stream !== undefined && message.stream !== this.stream) break;
        this.counters.audio++;
        this.dispatchEvent(new CustomEvent("audio", { detail: message }));
        break;
      case "audio_stop":
        // Another stream's barge-in must not silence this one.
        if (this.stream !== null && message.stream !== undefined && message.stream !== this.stream) break;
        this.dispatchEvent(new CustomEvent("message", { detail: message }));
        break;
      case "error":
        this.lastError = `${message.code}: ${message.message}`;
        this.counters.errors++;
        this.dispatchEvent(new CustomEvent("message", { detail: message }));
        break;
      default:
        this.dispatchEvent(new CustomEvent("message", { detail: message }));
    }
  }

  _onFrame(frame) {
    if (this.stream !== null && frame.stream !== this.stream) return;
    const weights = frame.weights;
    if (weights === null || typeof weights !== "object" || Array.isArray(weights)) {
      this._protocolError("a frame without a weights object");
      return;
    }
    if (typeof frame.t !== "number" || !Number.isFinite(frame.t)) {
      this._protocolError("a frame without a finite time t");
      return;
    }
    this.counters.frames++;
    this.dispatchEvent(new CustomEvent("frame", {
      detail: { stream: frame.stream ?? null, t: frame.t, seq: frame.seq ?? null, weights },
    }));
  }

  _onBinary(buffer) {
    let frame;
    try {
      frame = decodeBinaryFrame(buffer);
    } catch (error) {
      this._protocolError(error.message);
      return;
    }
    this._connected();
    if (this.channels === null || this.channels.length !== frame.values.length) {
      this.counters.dropped++; // no (matching) channels message yet
      return;
    }
    if (this.stream !== null && this.channelsStream !== null && this.channelsStream !== this.stream) return;
    const weights = {};
    this.channels.forEach((name, i) => { weights[name] = frame.values[i]; });
    this.counters.frames++;
    this.dispatchEvent(new CustomEvent("frame", {
      detail: { stream: this.channelsStream, t: frame.t, seq: frame.seq, weights },
    }));
  }
}
