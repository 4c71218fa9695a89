// AudioWorklet: both speakers' microphones (inputs 0 and 1, either may be unconnected)
// resampled to 16 kHz and cut into 40 ms frames of interleaved stereo PCM16, the
// protocol's audio. The audio clock is the page's frame clock: one message per frame,
// silent frames included, so the model sees real time even with no microphone at all.

import { Resampler, toPcm16 } from "./resample.js";

const SAMPLES_PER_FRAME = 640;

class CaptureProcessor extends AudioWorkletProcessor {
  constructor() {
    super();
    this.resamplers = [new Resampler(sampleRate), new Resampler(sampleRate)];
    this.pending = [[], []];
    this.frames = 0;
  }

  // The block of one input as mono (channels averaged); silence where nothing is connected.
  static mono(input, length) {
    if (!input || input.length === 0) return new Float32Array(length);
    if (input.length === 1) return input[0];
    const out = new Float32Array(length);
    for (const channel of input) for (let i = 0; i < length; i++) out[i] += channel[i] / input.length;
    return out;
  }

  process(inputs) {
    const length = 128;
    for (let speaker = 0; speaker < 2; speaker++) {
      const samples = this.resamplers[speaker].push(CaptureProcessor.mono(inputs[speaker], length));
      for (const s of samples) this.pending[speaker].push(s);
    }
    while (this.pending[0].length >= SAMPLES_PER_FRAME && this.pending[1].length >= SAMPLES_PER_FRAME) {
      const pcm = new Int16Array(2 * SAMPLES_PER_FRAME);
      const a = this.pending[0].splice(0, SAMPLES_PER_FRAME);
      const b = this.pending[1].splice(0, SAMPLES_PER_FRAME);
      for (let i = 0; i < SAMPLES_PER_FRAME; i++) {
        pcm[2 * i] = toPcm16(a[i]);
        pcm[2 * i + 1] = toPcm16(b[i]);
      }
      this.port.postMessage({ frame: this.frames++, pcm }, [pcm.buffer]);
    }
    return true;
  }
}

registerProcessor("vap-capture", CaptureProcessor);
