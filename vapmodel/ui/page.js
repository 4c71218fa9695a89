// The live page of `vapmodel serve --ui` (docs/live.md#the-live-page).
//
// Captures each speaker's camera and microphone (or none), streams 40 ms frames over the
// server's protocol (VAP1 binary frames, JSON answers), and shows what the model says.
// URL: ?a=camera|mic|none&b=...&start=1, ?room=NAME&speaker=a|b, #token=SECRET.

const FRAME_HZ = 25;
const SAMPLES_PER_FRAME = 640;
const AUDIO_BYTES = 2 * SAMPLES_PER_FRAME * 2;
const HEADER_BYTES = 12;
const CAMERA_FRAMES = 3;
const NO_PICTURES = 0;
const MAX_PICTURE_SIDE = 320; // camera frames are scaled down to this before JPEG encoding
const JPEG_QUALITY = 0.75;
const TIMELINE_FRAMES = 10 * FRAME_HZ;
const SPEAKERS = ["a", "b"];
const MOMENTS = {
  shift: { label: "shift", colour: "#2e8b57" },
  hold: { label: "hold", colour: "#c0392b" },
  pred_shift: { label: "S-pred", colour: "#808000" },
  pred_backchannel: { label: "BC-pred", colour: "#8e44ad" },
};
const CLOSE_REASONS = {
  1006: "the connection dropped (server stopped, network gone, or the handshake was refused: wrong token?)",
  1008: "the server dropped this page for breaking a limit",
  1009: "a frame was larger than the server accepts (--max-message-kb)",
  1011: "the model failed on the server (see its log)",
  1013: "the server is full or the room's seat is taken; try again later",
};

const $ = (selector, root = document) => root.querySelector(selector);

function settings() {
  const query = new URLSearchParams(location.search);
  const fragment = new URLSearchParams(location.hash.slice(1));
  const room = query.get("room");
  const speaker = query.get("speaker");
  return {
    sources: { a: query.get("a"), b: query.get("b") },
    start: query.get("start") === "1",
    room,
    seat: room ? SPEAKERS.indexOf(speaker) : -1,
    speaker,
    token: fragment.get("token"),
  };
}

// --- the page's state: counters, history, and the hooks on <body> ---------------------------

class Display {
  constructor() {
    this.frames = 0;
    this.face = [0, 0];
    this.sent = 0;
    this.skipped = 0;
    this.history = []; // the last TIMELINE_FRAMES answers
    this.moments = []; // markers on the timeline
    this.rtt = [];
    this.serverLatency = [];
    this.room = null;
    this.bars = SPEAKERS.map((key) => this.makeBars($(`#speaker-${key} .bars`)));
    this.timeline = $("#timeline");
    this.setStatus("idle");
  }

  makeBars(root) {
    const bars = {};
    for (const [name, label] of [["p_now", "p_now"], ["p_future", "p_future"], ["va", "VA"]]) {
      const caption = document.createElement("span");
      caption.textContent = label;
      const bar = document.createElement("div");
      bar.className = "bar";
      const fill = document.createElement("span");
      bar.append(fill);
      const value = document.createElement("span");
      value.className = "value";
      value.textContent = "–";
      root.append(caption, bar, value);
      bars[name] = { fill, value };
    }
    return bars;
  }

  setStatus(status, message) {
    document.body.dataset.status = status;
    const pill = $("#status");
    pill.textContent = status;
    pill.className = `status ${status}`;
    if (message !== undefined) this.say(message, status === "error");
  }

  say(text, isError = false) {
    const line = $("#message");
    line.textContent = text;
    line.classList.toggle("error", isError);
  }

  answer(answer, rtt) {
    this.frames += 1;
    answer.face.forEach((used, i) => { if (used) this.face[i] += 1; });
    document.body.dataset.frames = String(this.frames);
    document.body.dataset.faceAFrames = String(this.face[0]);
    document.body.dataset.faceBFrames = String(this.face[1]);
    if (rtt !== null) this.rtt.push(rtt);
    this.serverLatency.push(answer.latency_ms);
    for (const list of [this.rtt, this.serverLatency]) if (list.length > 100) list.shift();
    this.history.push(answer);
    if (this.history.length > TIMELINE_FRAMES) this.history.shift();
    for (const moment of answer.moments || []) this.addMoment(moment);
    if (answer.room) this.room = answer.room;
    SPEAKERS.forEach((_, i) => {
      for (const name of ["p_now", "p_future", "va"]) {
        const bar = this.bars[i][name];
        bar.fill.style.width = `${(100 * answer[name][i]).toFixed(1)}%`;
        bar.value.textContent = answer[name][i].toFixed(2);
      }
    });
  }

  addMoment(moment) {
    if (!(moment.type in MOMENTS)) return;
    this.moments.push(moment);
    const item = document.createElement("li");
    const kind = document.createElement("span");
    kind.className = "kind";
    kind.style.color = MOMENTS[moment.type].colour;
    kind.textContent = MOMENTS[moment.type].label;
    item.append(`${moment.time_s.toFixed(2)} s `, kind, ` → ${moment.speaker.toUpperCase()} (${moment.score.toFixed(2)})`);
    const ticker = $("#ticker");
    ticker.prepend(item);
    while (ticker.children.length > 12) ticker.lastChild.remove();
  }

  counters() {
    const median = (values) => {
      if (!values.length) return "–";
      const sorted = [...values].sort((x, y) => x - y);
      return `${sorted[Math.floor(sorted.length / 2)].toFixed(1)} ms`;
    };
    const rows = [
      ["frames sent", this.sent],
      ["frames answered", this.frames],
      ["frames skipped (server busy)", this.skipped],
      ["face used A / B", `${this.face[0]} / ${this.face[1]}`],
      ["round trip (median)", median(this.rtt)],
      ["server latency (median)", median(this.serverLatency)],
    ];
    if (this.room) {
      rows.push(["room devices A / B", this.room.present.map((p) => (p ? "on" : "off")).join(" / ")]);
      rows.push(["late frames dropped A / B", this.room.late.join(" / ")]);
      rows.push(["frames without A / B", this.room.missing.join(" / ")]);
    }
    const list = $("#counters");
    list.replaceChildren(...rows.flatMap(([name, value]) => {
      const dt = document.createElement("dt");
      dt.textContent = name;
      const dd = document.createElement("dd");
      dd.textContent = String(value);
      return [dt, dd];
    }));
  }

  drawTimeline() {
    const canvas = this.timeline;
    const g = canvas.getContext("2d");
    const { width, height } = canvas;
    g.clearRect(0, 0, width, height);
    const left = 70;
    const lanes = [["va", "VA"], ["p_now", "p_now"], ["p_future", "p_future"]];
    const laneHeight = height / lanes.length;
    const last = this.history.length ? this.history[this.history.length - 1].frame : 0;
    const first = last - TIMELINE_FRAMES + 1;
    const x = (frame) => left + ((frame - first) / TIMELINE_FRAMES) * (width - left);
    g.font = "20px system-ui, sans-serif";
    lanes.forEach(([name, label], lane) => {
      const top = lane * laneHeight + 6;
      const h = laneHeight - 12;
      g.fillStyle = "#f3f3f3";
      g.fillRect(left, top, width - left, h);
      g.strokeStyle = "#bbb";
      g.setLineDash([4, 4]);
      g.beginPath();
      g.moveTo(left, top + h / 2);
      g.lineTo(width, top + h / 2);
      g.stroke();
      g.setLineDash([]);
      g.fillStyle = "#444";
      g.fillText(label, 4, top + h / 2 + 7);
      ["#1f77b4", "#ff7f0e"].forEach((colour, speaker) => {
        g.strokeStyle = colour;
        g.lineWidth = 3;
        g.beginPath();
        this.history.forEach((answer, i) => {
          const px = x(answer.frame);
          const py = top + h * (1 - answer[name][speaker]);
          if (i === 0) g.moveTo(px, py); else g.lineTo(px, py);
        });
        g.stroke();
      });
    });
    this.moments = this.moments.filter((m) => m.frame >= first);
    let labelEnd = -Infinity; // a label only where it does not overlap the previous one
    for (const moment of this.moments) {
      const px = x(moment.frame);
      const { colour, label } = MOMENTS[moment.type];
      g.strokeStyle = colour;
      g.lineWidth = 2;
      g.beginPath();
      g.moveTo(px, 0);
      g.lineTo(px, height);
      g.stroke();
      const text = `${label} ${moment.speaker.toUpperCase()}`;
      if (px + 4 > labelEnd) {
        g.fillStyle = colour;
        g.fillText(text, px + 4, 22);
        labelEnd = px + 8 + g.measureText(text).width;
      }
    }
    g.fillStyle = "#666";
    g.fillText(`${(last / FRAME_HZ).toFixed(1)} s`, width - 80, height - 8);
  }
}

// --- capture: microphones through the AudioWorklet, camera pictures as JPEG -----------------

class Capture {
  constructor(display) {
    this.display = display;
    this.media = [null, null];
    this.videos = SPEAKERS.map((key) => $(`#speaker-${key} video`));
    this.canvas = document.createElement("canvas");
    this.context = null;
    this.worklet = null;
  }

  async open(sources, onFrame) {
    if (!window.isSecureContext) {
      throw new Error("the browser gives camera and microphone only to https:// or localhost pages: open the page through TLS or an SSH tunnel");
    }
    this.context = new AudioContext();
    await this.context.audioWorklet.addModule("capture-worklet.js");
    this.worklet = new AudioWorkletNode(this.context, "vap-capture", { numberOfInputs: 2, numberOfOutputs: 1 });
    const mute = this.context.createGain();
    mute.gain.value = 0;
    this.worklet.connect(mute).connect(this.context.destination);
    for (const [i, source] of sources.entries()) {
      if (!source || source.kind === "none" || source.kind === "remote") continue;
      const constraints = {
        audio: source.audio ? { deviceId: source.audio, echoCancellation: true } : true,
        video: source.kind === "camera" ? (source.video ? { deviceId: source.video } : { width: 640, height: 480 }) : false,
      };
      try {
        this.media[i] = await navigator.mediaDevices.getUserMedia(constraints);
      } catch (error) {
        throw new Error(`speaker ${SPEAKERS[i].toUpperCase()}: no ${source.kind === "camera" ? "camera/microphone" : "microphone"} (${error.name}: ${error.message}); allow access or pick another source`);
      }
      this.context.createMediaStreamSource(this.media[i]).connect(this.worklet, 0, i);
      if (source.kind === "camera") {
        this.videos[i].srcObject = this.media[i];
        this.videos[i].parentElement.classList.add("live");
        await this.videos[i].play();
      }
    }
    this.worklet.port.onmessage = (event) => onFrame(event.data.pcm);
    await this.context.resume();
  }

  hasCamera(i) {
    return Boolean(this.media[i] && this.media[i].getVideoTracks().length);
  }

  // The speaker's newest camera picture, scaled down, as JPEG bytes, with its size.
  async picture(i) {
    const video = this.videos[i];
    if (!this.hasCamera(i) || !video.videoWidth) return null;
    const scale = Math.min(1, MAX_PICTURE_SIDE / Math.max(video.videoWidth, video.videoHeight));
    this.canvas.width = Math.round(video.videoWidth * scale);
    this.canvas.height = Math.round(video.videoHeight * scale);
    this.canvas.getContext("2d").drawImage(video, 0, 0, this.canvas.width, this.canvas.height);
    const size = [this.canvas.width, this.canvas.height];
    const blob = await new Promise((resolve) => this.canvas.toBlob(resolve, "image/jpeg", JPEG_QUALITY));
    return { bytes: new Uint8Array(await blob.arrayBuffer()), size };
  }

  close() {
    for (const stream of this.media) if (stream) stream.getTracks().forEach((track) => track.stop());
    if (this.context) this.context.close();
    this.media = [null, null];
  }
}

// One VAP1 frame message: header, interleaved PCM16 audio, optional camera pictures.
function frameMessage(seq, pcm, pictures) {
  const withPictures = pictures.some(Boolean);
  const sizes = pictures.map((p) => (p ? p.bytes.length : 0));
  const length = HEADER_BYTES + AUDIO_BYTES + (withPictures ? 8 + sizes[0] + sizes[1] : 0);
  const buffer = new ArrayBuffer(length);
  const view = new DataView(buffer);
  const bytes = new Uint8Array(buffer);
  bytes.set([0x56, 0x41, 0x50, 0x31]); // "VAP1"
  view.setUint8(4, withPictures ? CAMERA_FRAMES : NO_PICTURES);
  view.setUint32(8, seq >>> 0, true);
  bytes.set(new Uint8Array(pcm.buffer, pcm.byteOffset, pcm.byteLength), HEADER_BYTES);
  if (withPictures) {
    view.setUint32(HEADER_BYTES + AUDIO_BYTES, sizes[0], true);
    view.setUint32(HEADER_BYTES + AUDIO_BYTES + 4, sizes[1], true);
    let at = HEADER_BYTES + AUDIO_BYTES + 8;
    for (const p of pictures) if (p) { bytes.set(p.bytes, at); at += p.bytes.length; }
  }
  return buffer;
}

// --- the session: connect, stream, answer ---------------------------------------------------

class Session {
  constructor(config, display) {
    this.config = config;
    this.display = display;
    this.capture = new Capture(display);
    this.socket = null;
    this.seq = 0;
    this.inFlight = new Map(); // seq -> {sentAt, sizes}: when it was sent, its pictures' sizes (face boxes)
    this.maxInFlight = 12;
    this.chain = Promise.resolve();
    this.encoding = 0;
    this.failed = false;
  }

  url() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const query = new URLSearchParams();
    if (this.config.room) {
      query.set("room", this.config.room);
      query.set("speaker", this.config.speaker);
    }
    if (this.config.token) query.set("token", this.config.token);
    const text = query.toString();
    return `${scheme}//${location.host}/${text ? `?${text}` : ""}`;
  }

  async start(sources) {
    this.display.setStatus("connecting", `connecting to ${location.host} ...`);
    await this.connect();
    await this.capture.open(sources, (pcm) => this.onAudioFrame(pcm));
    this.display.setStatus("streaming", "streaming: the model answers every 40 ms frame");
  }

  connect() {
    return new Promise((resolve, reject) => {
      const socket = new WebSocket(this.url());
      socket.binaryType = "arraybuffer";
      this.socket = socket;
      let opened = false;
      socket.onmessage = (event) => {
        const message = JSON.parse(event.data);
        if (message.type === "hello") {
          opened = true;
          this.hello(message);
          resolve();
        } else {
          this.onMessage(message);
        }
      };
      socket.onclose = (event) => {
        const reason = event.reason || CLOSE_REASONS[event.code] || `closed (code ${event.code})`;
        if (!opened) reject(new Error(`could not connect to ${location.host}: ${reason}`));
        else if (!this.failed) this.fail(`connection closed: ${reason}`);
      };
    });
  }

  hello(hello) {
    this.maxInFlight = Math.max(1, Math.floor(hello.limits.max_pending / 2));
    const model = hello.model || {};
    const details = [model.modality, model.backbone, model.weights && `${model.weights} weights`].filter(Boolean);
    $("#model").textContent = `model ${model.run || "?"}${details.length ? ` (${details.join(", ")})` : ""}`;
    if (hello.room) {
      const other = SPEAKERS[1 - this.config.seat];
      $(`#speaker-${other} .placeholder`).textContent = "on the other device";
      const room = $("#room");
      room.hidden = false;
      room.textContent = `room ${hello.room.name}: this device is speaker ${hello.room.speaker.toUpperCase()}; jitter buffer ${hello.room.buffer_ms} ms`;
    }
  }

  onMessage(message) {
    if (message.type === "frame") {
      const sent = message.seq === null ? undefined : this.inFlight.get(message.seq);
      const rtt = sent === undefined ? null : performance.now() - sent.sentAt;
      this.inFlight.delete(message.seq);
      this.drawBoxes(message, sent && sent.sizes);
      this.display.answer(message, rtt);
    } else if (message.type === "error") {
      this.inFlight.delete(message.seq);
      if (message.fatal) this.fail(`server: ${message.message} (${message.code})`);
      else if (message.code !== "late") this.display.say(`server: ${message.message}`, true);
    }
  }

  drawBoxes(answer, sizes) {
    SPEAKERS.forEach((key, i) => {
      const canvas = $(`#speaker-${key} canvas.overlay`);
      const g = canvas.getContext("2d");
      const rect = canvas.getBoundingClientRect();
      canvas.width = rect.width;
      canvas.height = rect.height;
      const box = answer.boxes && answer.boxes[i];
      if (!box || !sizes || !sizes[i]) return;
      const [w, h] = sizes[i]; // the picture the box is in; the video is shown "contain"ed
      const scale = Math.min(rect.width / w, rect.height / h);
      const dx = (rect.width - w * scale) / 2;
      const dy = (rect.height - h * scale) / 2;
      g.strokeStyle = i === 0 ? "#1f77b4" : "#ff7f0e";
      g.lineWidth = 3;
      g.strokeRect(dx + box[0] * scale, dy + box[1] * scale, (box[2] - box[0]) * scale, (box[3] - box[1]) * scale);
    });
  }

  onAudioFrame(pcm) {
    if (!this.socket || this.socket.readyState !== WebSocket.OPEN) return;
    if (this.inFlight.size + this.encoding >= this.maxInFlight) {
      this.display.skipped += 1; // the server is behind: skip rather than be dropped for flooding
      return;
    }
    const seq = this.seq++;
    const seats = this.config.seat >= 0 ? [this.config.seat] : [0, 1];
    this.encoding += 1;
    const pictures = Promise.all([0, 1].map((i) => (seats.includes(i) ? this.capture.picture(i) : null)));
    this.chain = this.chain.then(async () => {
      const shots = await pictures;
      this.encoding -= 1;
      if (this.socket.readyState !== WebSocket.OPEN) return;
      this.inFlight.set(seq, { sentAt: performance.now(), sizes: shots.map((p) => (p ? p.size : null)) });
      this.socket.send(frameMessage(seq, pcm, shots));
      this.display.sent += 1;
    }).catch((error) => this.fail(`sending a frame failed: ${error.message}`));
  }

  fail(text) {
    this.failed = true;
    this.display.setStatus("error", text);
    this.stop();
  }

  stop() {
    this.capture.close();
    if (this.socket && this.socket.readyState <= WebSocket.OPEN) this.socket.close(1000, "page stopped");
  }
}

// --- sources and controls -------------------------------------------------------------------

async function fillSources(config) {
  let devices = [];
  try {
    devices = await navigator.mediaDevices.enumerateDevices();
  } catch {
    devices = [];
  }
  const cameras = devices.filter((d) => d.kind === "videoinput");
  const microphones = devices.filter((d) => d.kind === "audioinput");
  SPEAKERS.forEach((key, i) => {
    const select = $(`#source-${key}`);
    const options = [["none", "none"]];
    if (config.room && config.seat !== i) {
      options.splice(0, 1, ["remote", `the other device (room ${config.room})`]);
    } else {
      options.push(["camera", "camera + microphone (default)"], ["mic", "microphone only (default)"]);
      cameras.forEach((camera, n) => {
        const mic = microphones[n % Math.max(1, microphones.length)];
        options.push([`camera:${camera.deviceId}:${mic ? mic.deviceId : ""}`, `${camera.label || `camera ${n + 1}`} + ${mic ? mic.label || "microphone" : "no microphone"}`]);
      });
      microphones.forEach((mic, n) => options.push([`mic:${mic.deviceId}`, `${mic.label || `microphone ${n + 1}`} only`]));
    }
    select.replaceChildren(...options.map(([value, label]) => new Option(label, value)));
    const wanted = config.sources[key];
    if (wanted && [...select.options].some((o) => o.value === wanted)) select.value = wanted;
  });
}

function chosenSource(key) {
  const [kind, video, audio] = $(`#source-${key}`).value.split(":");
  if (kind === "mic") return { kind, audio: video || null };
  return { kind, video: video || null, audio: audio || null };
}

function main() {
  const config = settings();
  const display = new Display();
  window.vapPage = { display, config }; // for the browser tests and the console
  let session = null;
  const button = $("#start");
  const start = async () => {
    const sources = SPEAKERS.map(chosenSource);
    SPEAKERS.forEach((key, i) => { $(`#speaker-${key} .source-name`).textContent = $(`#source-${key}`).selectedOptions[0].text; });
    session = new Session(config, display);
    window.vapPage.session = session;
    button.textContent = "Stop";
    try {
      await session.start(sources);
    } catch (error) {
      session.fail(error.message);
    }
  };
  button.addEventListener("click", () => {
    if (session && document.body.dataset.status !== "error" && document.body.dataset.status !== "idle") {
      session.stop();
      session = null;
      display.setStatus("idle", "stopped");
      button.textContent = "Start";
    } else {
      start();
    }
  });
  setInterval(() => { display.drawTimeline(); display.counters(); }, 100);
  fillSources(config).then(() => { if (config.start) start(); });
}

main();
