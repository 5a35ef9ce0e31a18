// Plays "audio" messages in step with the frames (Web Audio).
//
// An audio message's "t" is the frame time (the "t" of frame messages, in
// seconds) at which its first sample must be heard. The player learns how
// frame times map to its AudioContext's clock from the frames themselves:
// for each frame, arrival time minus t; the smallest value over the last
// couple of seconds is the least-delayed estimate. A chunk is then started
// at t + that offset (+ the user's delay), or, when it is already late,
// from the right sample into it.

import { decodeAudio } from "./dam_live.js";

const OFFSET_WINDOW = 120; // frames (2 s at 60 fps)

export class AudioPlayer {
  /**
   * @param {Object} [options]
   * @param {number} [options.delay=0] extra seconds added to every start (sync knob).
   * @param {number} [options.maxQueued=30] most seconds of audio scheduled ahead;
   *   chunks beyond it are dropped and counted.
   * @param {Function} [options.AudioContext=globalThis.AudioContext]
   */
  constructor(options = {}) {
    this.delay = options.delay ?? 0;
    this.maxQueued = options.maxQueued ?? 30;
    this.AudioContextClass = options.AudioContext || globalThis.AudioContext || globalThis.webkitAudioContext;
    this.ctx = null;
    this.offsets = [];
    this.sources = new Set();
    this.queuedUntil = 0;
    this.stats = { chunks: 0, scheduled: 0, late: 0, dropped: 0, errors: 0, samples: 0 };
    this.lastStart = null; // {ahead, skipped}: seconds the last chunk was scheduled ahead of now, and skipped
    this.lastError = null;
  }

  /** The AudioContext state ("none" before the first chunk or unlock()). */
  get state() {
    return this.ctx ? this.ctx.state : "none";
  }

  _context() {
    if (!this.ctx && this.AudioContextClass) {
      this.ctx = new this.AudioContextClass();
      // A suspended context's clock stands still: offsets measured then are
      // meaningless once it runs.
      this.ctx.onstatechange = () => { this.offsets = []; };
    }
    return this.ctx;
  }

  /** Create the AudioContext now (suspended until a gesture unless autoplay is allowed),
   * so the frame-time mapping is known before the first audio arrives. */
  prepare() {
    try {
      this._context();
    } catch (error) {
      this.lastError = String(error.message || error);
    }
    return this.state;
  }

  /** Create / resume the AudioContext; call from a user gesture (click). */
  async unlock() {
    const ctx = this._context();
    if (ctx && ctx.state === "suspended") await ctx.resume();
    return this.state;
  }

  /** Record that the frame of time *t* (seconds) arrived now. */
  noteFrame(t) {
    if (!this.ctx || this.ctx.state !== "running") return;
    this.offsets.push(this.ctx.currentTime - t);
    if (this.offsets.length > OFFSET_WINDOW) this.offsets.shift();
  }

  /** Seconds to add to a frame time to get AudioContext time, or null. */
  offset() {
    return this.offsets.length ? Math.min(...this.offsets) : null;
  }

  /**
   * Schedule one audio message.
   *
   * @param {Object} message {type:"audio", t, rate, channels, encoding, data}
   * @returns {boolean} true if (part of) it was scheduled.
   */
  play(message) {
    this.stats.chunks++;
    let decoded;
    try {
      decoded = decodeAudio(message);
    } catch (error) {
      this.stats.errors++;
      this.lastError = error.message;
      return false;
    }
    const ctx = this._context();
    if (!ctx) {
      this.stats.dropped++;
      this.lastError = "this browser has no Web Audio";
      return false;
    }
    if (ctx.state !== "running") {
      // Locked until a user gesture (the page's "Enable audio" button):
      // scheduled on a stopped clock, the chunk would play late.
      ctx.resume().catch(() => {});
      this.stats.dropped++;
      this.lastError = "audio is locked until a click (Enable audio)";
      return false;
    }
    const frames = decoded.channels[0].length;
    if (frames === 0) return false;
    const duration = frames / decoded.rate;
    const now = ctx.currentTime;
    const offset = this.offset();
    const t = typeof message.t === "number" && Number.isFinite(message.t) ? message.t : null;
    let when = offset === null || t === null ? now : t + offset + this.delay;
    let skip = 0;
    if (when < now) {
      skip = now - when;
      when = now;
      if (skip >= duration) {
        this.stats.late++;
        return false;
      }
    }
    if (when + duration - skip - now > this.maxQueued || this.queuedUntil - now > this.maxQueued) {
      this.stats.dropped++;
      return false;
    }
    const buffer = ctx.createBuffer(decoded.channels.length, frames, decoded.rate);
    decoded.channels.forEach((samples, c) => buffer.copyToChannel(samples, c));
    const source = ctx.createBufferSource();
    source.buffer = buffer;
    source.connect(ctx.destination);
    source.onended = () => this.sources.delete(source);
    source.start(when, skip);
    this.lastStart = { ahead: when - now, skipped: skip };
    this.sources.add(source);
    this.queuedUntil = Math.max(this.queuedUntil, when + duration - skip);
    this.stats.scheduled++;
    this.stats.samples += frames;
    if (skip > 0) this.stats.late++;
    return true;
  }

  /** Stop everything scheduled (barge-in, disconnect). */
  stop() {
    for (const source of this.sources) {
      try { source.stop(); } catch (error) { /* not started */ }
    }
    this.sources.clear();
    this.queuedUntil = 0;
  }

  /** Forget the frame-time mapping (a new connection has a new clock). */
  reset() {
    this.stop();
    this.offsets = [];
  }
}
