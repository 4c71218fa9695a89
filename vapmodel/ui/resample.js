// Streaming sample-rate conversion to the protocol's 16 kHz, for the capture worklet.
//
// A windowed-sinc low-pass (Blackman window, cut-off at 90 % of the lower Nyquist rate)
// evaluated at each output instant: correct for any input rate (44.1, 48, 96 kHz ...),
// causal up to its half-width (about 1 ms of look-ahead), no aliasing of what lies above
// 8 kHz. The kernel is tabulated at 64 points per input sample, so no trigonometry runs
// in the audio thread.

const TABLE_STEPS = 64;
const ZERO_CROSSINGS = 16;

export class Resampler {
  constructor(inRate, outRate = 16000) {
    this.ratio = inRate / outRate; // input samples per output sample
    this.passThrough = inRate === outRate;
    const cutoff = 0.9 * Math.min(1, outRate / inRate); // of the input's Nyquist rate
    this.half = Math.ceil(ZERO_CROSSINGS / cutoff); // kernel half-width, input samples
    this.table = new Float32Array(2 * this.half * TABLE_STEPS + 1);
    for (let i = 0; i < this.table.length; i++) {
      const x = i / TABLE_STEPS - this.half;
      const sinc = x === 0 ? 1 : Math.sin(Math.PI * cutoff * x) / (Math.PI * cutoff * x);
      const w = 0.42 + 0.5 * Math.cos((Math.PI * x) / this.half) + 0.08 * Math.cos((2 * Math.PI * x) / this.half);
      this.table[i] = sinc * w;
    }
    this.buffer = new Float32Array(this.half); // zeros before the first sample
    this.start = -this.half; // input index of buffer[0]
    this.next = 0; // input position of the next output sample
  }

  // Resample one block of input; returns the output samples it completes (maybe none).
  push(input) {
    if (this.passThrough) return Float32Array.from(input);
    const joined = new Float32Array(this.buffer.length + input.length);
    joined.set(this.buffer);
    joined.set(input, this.buffer.length);
    const end = this.start + joined.length; // one past the last input index held
    const out = [];
    while (this.next + this.half < end) {
      const first = Math.ceil(this.next - this.half);
      const last = Math.floor(this.next + this.half);
      let acc = 0;
      let weights = 0;
      for (let k = first; k <= last; k++) {
        const w = this.table[Math.round((k - this.next + this.half) * TABLE_STEPS)];
        acc += w * joined[k - this.start];
        weights += w;
      }
      out.push(acc / weights);
      this.next += this.ratio;
    }
    const keep = Math.floor(this.next - this.half) - this.start;
    this.buffer = joined.slice(Math.max(0, keep));
    this.start += Math.max(0, keep);
    return Float32Array.from(out);
  }
}

// Float samples in [-1, 1] to PCM16 the way the server's encoder does (round, clip).
export function toPcm16(value) {
  return Math.max(-32768, Math.min(32767, Math.round(value * 32768)));
}
