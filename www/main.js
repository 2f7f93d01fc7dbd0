// The page: loads the exported weights once (Cache Storage), starts the workers, and pipelines
// ticks. Single mode: one simulation worker and decoder workers; while the decoders turn tick
// t's imagined latents into frames, the simulation worker already computes tick t + 1.
// Compare mode: two simulation workers, DynaDreamer's and STORM's, drive the same episode (same
// seed, and the driving model's actions given to the other, so both see the same real frames);
// each decodes its strip and draws it into its own OffscreenCanvas. The page thread draws the
// real view and the read-outs. The URL holds the state (state.js).
import { readState, stateUrl, writeState } from './state.js';
import { trackKeys } from './keyboard.js';
import { setupEditor } from './editor.js';

const HORIZON = 16;
const CONTEXT_FRAMES = 4;
const THETA = [
  ['m', 'kg', 0], ['I_z', 'kg·m²', 0], ['l_f', 'm', 2], ['l_r', 'm', 2],
  ['C_f', 'N/rad', 0], ['C_r', 'N/rad', 0], ['δ_max', 'rad', 3],
];
// Theta::COMBINATION_NAMES of the core crate, from θ in THETA's order.
const COMBINATIONS = [
  ['C_f/m', 'm/s²/rad', ([m, , , , cf]) => cf / m],
  ['C_r/m', 'm/s²/rad', ([m, , , , , cr]) => cr / m],
  ['l_f·C_f/I_z', '1/s²/rad', ([m, iz, lf, , cf]) => lf * cf / iz],
  ['l_r·C_r/I_z', '1/s²/rad', ([m, iz, , lr, , cr]) => lr * cr / iz],
];
const EGO = [['v_x', 'm/s'], ['v_y', 'm/s'], ['a_x', 'm/s²'], ['a_y', 'm/s²'], ['ω', 'rad/s'], ['ω̇', 'rad/s²']];
const REWARD_TERMS = ['speed', 'lateral', 'heading', 'waypoint', 'stability', 'collision', 'destination'];
const PHASES = ['identify', 'encode', 'act', 'imagine', 'decode', 'env'];
const STEP_SECONDS = 0.1;
const MODEL_NAMES = { dynadreamer: 'DynaDreamer', storm: 'STORM' };

const params = new URLSearchParams(location.search);
const state = readState();
const $ = (id) => document.getElementById(id);
const ui = {
  vehicle: $('vehicle'), scenario: $('scenario'), driver: $('driver'), seed: $('seed'),
  mode: $('mode'), lead: $('lead'), play: $('play'), step: $('step'),
  restart: $('restart'), speed: $('speed'), overlay: $('overlay'), lookahead: $('lookahead'),
  loop: $('loop'), status: $('status'), bev: $('bev'), caption: $('bev-caption'),
  copyLink: $('copy-link'), link: $('link'), replay: $('replay'), saveRecording: $('save-recording'),
  loadRecording: $('load-recording'),
};

window.__ready = false;
window.__stats = {
  ticks: 0, ticks_per_sec: 0, imagined_frames: 0, theta_hat: [], theta_true: [], episodes: 0,
  step: 0, end: null, decoders: 0, theta_rel_err_5s: null, theta_hat_5s: null, errors: [],
  driver: null, mode: state.mode, action: [0, 0], ego: [], fingerprint: null, replay: null,
  compare: null, episode_psnr: [], fingerprints: {},
};

function setStatus(text, error = false) {
  ui.status.textContent = text;
  ui.status.classList.toggle('error', error);
  if (error) window.__stats.errors.push(text);
}

// ---------- weights, fetched once and kept in Cache Storage ----------

async function fetchBytes(cache, url) {
  let response = cache ? await cache.match(url) : undefined;
  if (!response) {
    response = await fetch(url);
    if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
    if (cache) await cache.put(url, response.clone());
  }
  return new Uint8Array(await response.arrayBuffer());
}

// The export in `dir` (weights/ or weights/storm/). Each export's cache is named after its
// config, so a new export gets a new cache and the old one is dropped.
async function loadWeights(dir) {
  const configResponse = await fetch(`${dir}config.json`, { cache: 'no-cache' });
  if (!configResponse.ok) throw new Error(`${dir}config.json: HTTP ${configResponse.status}`);
  const config = await configResponse.text();
  let hash = 0;
  for (const c of config) hash = (hash * 31 + c.charCodeAt(0)) >>> 0;
  const prefix = `dynadreamer-weights-${dir.replace(/\W/g, '')}-`;
  const name = `${prefix}${hash.toString(16)}`;
  let cache = null;
  if (self.caches) {
    try {
      for (const key of await caches.keys()) {
        if (key.startsWith(prefix) && key !== name) await caches.delete(key);
      }
      cache = await caches.open(name);
    } catch { cache = null; } // e.g. an insecure origin: plain fetches then
  }
  const card = JSON.parse(config);
  const [wm, actor, egodyn] = await Promise.all([
    fetchBytes(cache, `${dir}wm.safetensors`),
    fetchBytes(cache, `${dir}actor.safetensors`).catch(() => null),
    card.egodyn ? fetchBytes(cache, `${dir}egodyn.safetensors`) : null,
  ]);
  return { config, card, wm, actor, egodyn };
}

// ---------- workers ----------

function startWorker(url, label) {
  const worker = new Worker(new URL(url, import.meta.url), { type: 'module' });
  worker.label = label;
  // Replies someone awaits (`call`) go to them, errors of those calls too; everything else
  // goes to `worker.handle`, and any other error stops playing.
  worker.waiters = {};
  worker.onmessage = (event) => {
    const m = event.data;
    if (m.type === 'error') {
      const waiter = Object.values(worker.waiters).find((w) => w.during === m.during);
      if (waiter) {
        delete worker.waiters[waiter.reply];
        waiter.reject(new Error(m.message));
        return;
      }
      setStatus(`${label} (${m.during}): ${m.message}`, true);
      stop();
      simBusy = false;
      return;
    }
    const waiter = worker.waiters[m.type];
    if (waiter) {
      delete worker.waiters[m.type];
      waiter.resolve(m);
    } else {
      worker.handle?.(m);
    }
  };
  worker.onerror = (event) => setStatus(`${label}: ${event.message}`, true);
  worker.call = (message, reply, transfer = []) => new Promise((resolve, reject) => {
    worker.waiters[reply] = { resolve, reject, reply, during: message.type };
    worker.postMessage(message, transfer);
  });
  return worker;
}

const compare = state.mode === 'compare';
const requested = params.get('decoders');
const decoderCount = compare ? 0 : requested !== null
  ? Math.max(0, Math.min(4, Number(requested)))
  : 2;
let sim = null; // the driving model's worker
let follower = null; // compare mode: the other model's worker, given the same actions
let cards = {};
let decoders = [];
let frameSize = 64;
const keys = trackKeys(() => ui.driver.value === 'you' && playing);

// ---------- pipelined ticks ----------

let playing = false;
let simBusy = false;
let nextId = 0;
let lastSent = 0;
let episodeOver = false;
let episodeClosed = false;
const pending = new Map(); // id -> { tick, parts, frames, follow }
let rendered = -1;
let renderTimes = [];
let history = []; // imagined strips of recent ticks, newest last
let contextFrames = [];
let episode = { ret: 0, steps: 0, seed: 0 };
let thetaSeries = null;
let egoSeries = null;
let recording = null; // the last episode's recording, for replay and download
let replayRecording = null; // the recording the next episode replays
let replayOnEdit = false; // it replays an episode's actions on an edited chassis

function interval() {
  const speed = ui.speed.value;
  return speed === 'max' ? 0 : 1000 * STEP_SECONDS / Number(speed);
}

function backlog() {
  let n = 0;
  for (const p of pending.values()) if (p.parts > 0 || (compare && !p.follow)) n += 1;
  return n;
}

function pump(single = false) {
  if (!sim || simBusy || episodeOver) return;
  if (!single && !playing) return;
  if (backlog() > 1) return; // the decoders, or the follower, set the pace
  const wait = lastSent + interval() - performance.now();
  if (!single && wait > 0) { setTimeout(() => pump(), wait); return; }
  simBusy = true;
  lastSent = performance.now();
  const id = nextId++;
  sim.postMessage({ type: 'step', id, keys: { ...keys } });
}

function onTick(t) {
  simBusy = false;
  if (t.end || t.replayDone) episodeOver = true;
  const entry = { tick: t, parts: 0, frames: [], follow: null };
  pending.set(t.id, entry);
  if (compare) {
    follower.postMessage({ type: 'step', id: t.id, action: t.action });
  } else if (t.count > 0 && t.latents.length > 0) {
    // Split the strip across the decoders, whole frames each.
    const latent = t.latents.length / t.count;
    const per = Math.ceil(t.count / decoders.length);
    for (let part = 0, first = 0; first < t.count; part++, first += per) {
      const n = Math.min(per, t.count - first);
      const latents = t.latents.slice(first * latent, (first + n) * latent);
      entry.parts += 1;
      decoders[part].postMessage({ type: 'decode', id: t.id, part, latents }, [latents.buffer]);
    }
  } else if (t.count > 0) {
    entry.frames = [t.imagined];
  }
  pump();
  flush();
}

function onFollow(t) {
  const entry = pending.get(t.id);
  if (!entry) return;
  entry.follow = t;
  flush();
  pump();
}

function onFrames(m) {
  const entry = pending.get(m.id);
  if (!entry) return;
  entry.frames[m.part] = m.frames;
  entry.parts -= 1;
  flush();
  pump();
}

function flush() {
  // Ticks are drawn in order, each once its frames (or its follower's tick) are all back.
  for (;;) {
    const entry = pending.get(rendered + 1);
    if (!entry || entry.parts > 0 || (compare && !entry.follow)) break;
    pending.delete(rendered + 1);
    rendered += 1;
    render(entry.tick, entry.frames, entry.follow);
  }
  if (episodeOver && pending.size === 0 && !simBusy) endOfEpisode();
}

// ---------- drawing ----------

function makeCanvases(container, n) {
  container.replaceChildren();
  return Array.from({ length: n }, () => {
    const c = document.createElement('canvas');
    c.width = frameSize; c.height = frameSize;
    container.appendChild(c);
    return c;
  });
}

let contextCanvases = [];
let imaginedCanvases = [];

function toImage(rgba, offset = 0) {
  const size = frameSize * frameSize * 4;
  return new ImageData(new Uint8ClampedArray(rgba.buffer, rgba.byteOffset + offset * size, size), frameSize, frameSize);
}

function splitFrames(parts, count) {
  const frames = [];
  for (const part of parts) {
    const n = part.length / (frameSize * frameSize * 4);
    for (let i = 0; i < n && frames.length < count; i++) frames.push(toImage(part, i));
  }
  return frames;
}

const scratch = document.createElement('canvas');

function drawReal(t, imagined) {
  const real = toImage(t.bev);
  const ctx = ui.bev.getContext('2d');
  ctx.putImageData(real, 0, 0);
  // The imagined frame for "now" was made `k` ticks ago, k − 1 steps into its strip.
  const k = Number(ui.lookahead.value);
  const then = history[history.length - k];
  const overlay = !compare && ui.overlay.checked && then && then[k - 1];
  if (overlay) {
    scratch.width = frameSize; scratch.height = frameSize;
    scratch.getContext('2d').putImageData(then[k - 1], 0, 0);
    ctx.globalAlpha = 0.5;
    ctx.drawImage(scratch, 0, 0);
    ctx.globalAlpha = 1;
  }
  ui.bev.classList.toggle('overlay', Boolean(overlay));
  ui.caption.textContent = overlay
    ? `real bird's-eye view with, blended over it, the frame the world model imagined ${k} step${k > 1 ? 's' : ''} (${(k * STEP_SECONDS).toFixed(1)} s) earlier for this moment`
    : "the real bird's-eye view: route blue, ego red, others green";
  history.push(imagined);
  if (history.length > HORIZON) history.shift();
  contextFrames.push(real);
  if (contextFrames.length > CONTEXT_FRAMES) contextFrames.shift();
  contextCanvases.forEach((c, i) => {
    const f = contextFrames[contextFrames.length - CONTEXT_FRAMES + i];
    const g = c.getContext('2d');
    if (f) g.putImageData(f, 0, 0); else g.clearRect(0, 0, frameSize, frameSize);
  });
  imaginedCanvases.forEach((c, i) => {
    if (imagined[i]) c.getContext('2d').putImageData(imagined[i], 0, 0);
  });
}

// Compare mode: each model's score row under its strip (the strips themselves are drawn by
// the workers).
function drawScores(models) {
  for (const { key, tick } of models) {
    const im = tick.imagination;
    const row = $(`psnr-${key}`);
    const cells = row.cells;
    for (let k = 0; k < HORIZON; k++) {
      const db = im?.psnr_by_lookahead[k];
      const text = db == null ? '–' : db.toFixed(1);
      if (cells[k + 1].textContent !== text) cells[k + 1].textContent = text;
    }
    $(`running-${key}`).textContent = im?.running_psnr == null ? '–'
      : `${im.running_psnr.toFixed(2)} dB over ${im.frames_scored} frames`;
  }
}

function render(t, parts, follow) {
  const imagined = compare ? [] : splitFrames(parts, t.count);
  drawReal(t, imagined);

  episode.ret += t.reward;
  episode.steps = t.step;
  const time = t.step * STEP_SECONDS;
  renderTimes.push(performance.now());
  if (renderTimes.length > 30) renderTimes.shift();
  const span = (renderTimes[renderTimes.length - 1] - renderTimes[0]) / 1000;
  const rate = renderTimes.length > 1 && span > 0 ? (renderTimes.length - 1) / span : 0;

  const rel = t.thetaHat.map((v, i) => (v - t.thetaTrue[i]) / t.thetaTrue[i]);
  const s = window.__stats;
  s.ticks += 1;
  s.ticks_per_sec = rate;
  s.imagined_frames = compare ? t.drawn : imagined.length;
  s.theta_hat = t.thetaHat;
  s.theta_true = t.thetaTrue;
  s.step = t.step;
  s.end = t.end;
  s.vehicle = t.vehicle;
  s.action = t.action;
  s.ego = t.ego;
  s.fingerprint = t.fingerprint;
  s.fingerprints[t.step] = t.fingerprint;
  s.timing = Object.fromEntries(PHASES.map((p, i) => [p, t.timing[i]]));
  if (compare) {
    const models = [{ key: state.lead, tick: t }, { key: other(state.lead), tick: follow }];
    drawScores(models);
    s.compare = {
      lead: state.lead,
      same_world: t.fingerprint === follow.fingerprint,
      models: Object.fromEntries(models.map(({ key, tick }) => [key, {
        frames: tick.drawn, running_psnr: tick.imagination?.running_psnr ?? null,
        frames_scored: tick.imagination?.frames_scored ?? 0,
        psnr_by_lookahead: tick.imagination?.psnr_by_lookahead ?? [],
        timing: Object.fromEntries(PHASES.map((p, i) => [p, tick.timing[i]])),
      }])),
    };
    if (!s.compare.same_world) setStatus(`the two workers' worlds differ at step ${t.step}`, true);
  }
  if (t.step === Math.round(5 / STEP_SECONDS) && rel.length) {
    s.theta_hat_5s = t.thetaHat;
    s.theta_rel_err_5s = Object.fromEntries(THETA.map(([n], i) => [n, rel[i]]));
    s.theta_mean_abs_rel_err_5s = rel.reduce((a, r) => a + Math.abs(r), 0) / rel.length;
    s.combination_rel_err_5s = Object.fromEntries(COMBINATIONS.map(([n, , of]) =>
      [n, (of(t.thetaHat) - of(t.thetaTrue)) / of(t.thetaTrue)]));
  }
  if (t.replayDone && replayOnEdit) {
    s.replay = { fingerprint: t.fingerprint, on_edited_chassis: true, steps: t.step };
    setStatus(`drove the recorded ${t.step} actions again on the edited chassis`);
    episodeOver = true;
  } else if (t.replayDone) {
    s.replay = { fingerprint: t.fingerprint, expected: t.replayExpected, identical: t.fingerprint === t.replayExpected, steps: t.step };
    setStatus(s.replay.identical
      ? `replayed ${t.step} steps bit-identically: world fingerprint ${t.fingerprint}`
      : `the replay drove another world: ${t.fingerprint} against ${t.replayExpected}`, !s.replay.identical);
    episodeOver = true;
  }

  fillTables(t, rel, rate, time);
  if (t.thetaHat.length) {
    thetaSeries[0].push(time);
    THETA.forEach((_, i) => thetaSeries[i + 1].push(t.thetaHat[i] / t.thetaTrue[i]));
    thetaSeries[8].push(0.8); thetaSeries[9].push(1.2);
    thetaPlot.setData(thetaSeries);
  }
  if (t.egoPredicted.length) {
    egoSeries[0].push(time);
    egoSeries[1].push(t.ego[0]); egoSeries[2].push(t.egoPredicted[0]);
    egoSeries[3].push(t.ego[4]); egoSeries[4].push(t.egoPredicted[4]);
    egoPlot.setData(egoSeries);
  }
  if (s.ticks === 1) window.__ready = true;
}

function fillTables(t, rel, rate, time) {
  const s = window.__stats;
  fillTable('theta-table', THETA.map(([name, unit, digits], i) => {
    const err = rel[i];
    return [`${name} (${unit})`, t.thetaHat.length ? t.thetaHat[i].toFixed(digits) : '–',
      t.thetaTrue[i].toFixed(digits),
      { text: t.thetaHat.length ? `${(100 * err).toFixed(1)} %` : '–', cls: Math.abs(err) <= 0.2 ? 'good' : 'bad' }];
  }));
  fillTable('combination-table', COMBINATIONS.map(([name, unit, of]) => {
    const truth = of(t.thetaTrue);
    if (!t.thetaHat.length) return [`${name} (${unit})`, '–', truth.toFixed(1), '–'];
    const hat = of(t.thetaHat);
    const err = (hat - truth) / truth;
    return [`${name} (${unit})`, hat.toFixed(1), truth.toFixed(1),
      { text: `${(100 * err).toFixed(1)} %`, cls: Math.abs(err) <= 0.2 ? 'good' : 'bad' }];
  }));
  fillTable('ego-table', EGO.map(([name, unit], i) => [`${name} (${unit})`,
    t.egoPredicted.length ? t.egoPredicted[i].toFixed(3) : '–', t.ego[i].toFixed(3)]));
  fillTable('episode-table', [
    ['vehicle', t.vehicle], ['scenario', ui.scenario.value], ['driver', driverLabel()],
    ['seed', String(episode.seed)],
    ['step', `${t.step} (${time.toFixed(1)} s)`], ['return', episode.ret.toFixed(2)],
    ['action', `acc ${t.action[0].toFixed(2)}, steer ${t.action[1].toFixed(2)}`],
    ['outcome', t.end ?? 'driving'],
    ['world fingerprint', t.fingerprint],
    ['mean |θ̂ error| at 5 s', s.theta_mean_abs_rel_err_5s == null ? '–' : `${(100 * s.theta_mean_abs_rel_err_5s).toFixed(1)} %`],
  ]);
  fillTable('reward-table', REWARD_TERMS.map((name, i) => [name, t.rewardTerms[i].toFixed(3)]));
  fillTable('speed-table', [
    ['ticks per second', rate.toFixed(1)],
    [compare ? 'simulation workers' : 'decoder workers', String(compare ? 2 : decoders.length)],
    ...PHASES.map((p, i) => [`${p} (ms)`, t.timing[i].toFixed(1)]),
  ]);
}

function fillTable(id, rows) {
  const body = $(id).tBodies[0];
  while (body.rows.length > rows.length) body.deleteRow(-1);
  rows.forEach((cells, r) => {
    const row = body.rows[r] ?? body.insertRow();
    cells.forEach((cell, c) => {
      const td = row.cells[c] ?? row.insertCell();
      const { text, cls } = typeof cell === 'object' ? cell : { text: cell, cls: '' };
      if (td.textContent !== text) td.textContent = text;
      td.className = cls;
    });
  });
}

// ---------- plots ----------

const palette = ['#ff7f50', '#ffd166', '#06d6a0', '#4cc9f0', '#b388ff', '#f72585', '#cdd6df'];
let thetaPlot = null;
let egoPlot = null;

function makePlots() {
  const width = Math.min(460, $('readouts').clientWidth || 460);
  const axes = [{ stroke: '#8e9aa6', grid: { stroke: '#243040' } }, { stroke: '#8e9aa6', grid: { stroke: '#243040' } }];
  thetaPlot?.destroy();
  egoPlot?.destroy();
  // θ̂/θ* on a log axis: a factor of two off reads the same above and below the truth.
  thetaPlot = new uPlot({
    width, height: 200, axes, scales: { x: { time: false }, y: { distr: 3, log: 2 } },
    series: [{ label: 't (s)' },
      ...THETA.map(([name], i) => ({ label: name, stroke: palette[i], width: 1.5 })),
      { label: '−20 %', stroke: '#8e9aa6', dash: [4, 4], width: 1 },
      { label: '+20 %', stroke: '#8e9aa6', dash: [4, 4], width: 1 }],
  }, [[], [], [], [], [], [], [], [], [], []], $('theta-plot'));
  egoPlot = new uPlot({
    width, height: 170, axes, scales: { x: { time: false } },
    series: [{ label: 't (s)' },
      { label: 'v_x', stroke: '#4cc9f0', width: 1.5 }, { label: 'v̂_x', stroke: '#4cc9f0', dash: [3, 3], width: 1.5 },
      { label: 'ω', stroke: '#ffd166', width: 1.5 }, { label: 'ω̂', stroke: '#ffd166', dash: [3, 3], width: 1.5 }],
  }, [[], [], [], [], []], $('ego-plot'));
}

// ---------- episodes and controls ----------

function other(key) { return key === 'storm' ? 'dynadreamer' : 'storm'; }

function driverLabel() {
  const d = ui.driver.value;
  const who = { agent: `${compare ? `${MODEL_NAMES[state.lead]}'s ` : ''}agent`, expert: 'expert', you: 'you (keyboard)', replay: 'replay of a recording' }[d];
  return compare ? `${who}; ${MODEL_NAMES[other(state.lead)]} follows the same actions` : who;
}

function currentState() {
  return {
    mode: state.mode, lead: state.lead, vehicle: ui.vehicle.value, scenario: ui.scenario.value,
    seed: Number(ui.seed.value) || 0, driver: ui.driver.value === 'replay' ? null : ui.driver.value,
    spec: editor.customSpec(),
  };
}

async function newEpisode() {
  stop();
  // Let ticks in flight land before the session is replaced.
  while (simBusy || pending.size > 0) await new Promise((r) => setTimeout(r, 10));
  // The episode that ends here is kept, for "replay" and "download".
  if (window.__stats.ticks > 0 && ui.driver.value !== 'replay') {
    recording = (await sim.call({ type: 'recording' }, 'recording')).recording;
    ui.replay.disabled = false;
    ui.saveRecording.disabled = false;
  }
  const replaying = ui.driver.value === 'replay';
  if (replaying && !replayRecording) {
    setStatus('nothing to replay yet: drive an episode first, or load a recording');
    ui.driver.value = 'agent';
  }
  episodeOver = false;
  episodeClosed = false;
  pending.clear();
  nextId = 0;
  rendered = -1;
  history = [];
  contextFrames = [];
  renderTimes = [];
  const spec = editor.customSpec();
  const start = ui.driver.value === 'replay'
    ? replayRecording.start
    : { scenario: ui.scenario.value, vehicle: ui.vehicle.value, spec, seed: Number(ui.seed.value) || 0, horizon: HORIZON };
  episode = { ret: 0, steps: 0, seed: start.seed };
  thetaSeries = Array.from({ length: 10 }, () => []);
  egoSeries = Array.from({ length: 5 }, () => []);
  makePlots();
  Object.assign(window.__stats, {
    theta_rel_err_5s: null, theta_mean_abs_rel_err_5s: null, combination_rel_err_5s: null,
    theta_hat_5s: null, end: null, replay: null, fingerprints: {},
  });
  const driver = ui.driver.value;
  const resets = [sim.call({ type: 'reset', start, driver, recording: replayRecording }, 'reset')];
  if (follower) resets.push(follower.call({ type: 'reset', start, driver: 'follow' }, 'reset'));
  await Promise.all(resets);
  window.__stats.driver = driver;
  window.__stats.episodes += 1;
  if (driver !== 'replay') writeState(currentState());
  const what = spec ? `${spec.name} (custom chassis)` : start.vehicle;
  setStatus(`${what} on ${start.scenario}, seed ${start.seed}, driven by ${driverLabel()}`);
  if (driver === 'you') setStatus(`${ui.status.textContent}: hold ↑/W to accelerate, ↓/S to brake, ←→/AD to steer`);
}

function endOfEpisode() {
  if (episodeClosed) return;
  episodeClosed = true;
  const s = window.__stats;
  if (!s.replay) setStatus(`episode over (${s.end}) after ${episode.steps} steps, return ${episode.ret.toFixed(1)}`);
  if (compare && s.compare) {
    s.episode_psnr.push({
      seed: episode.seed, steps: episode.steps,
      ...Object.fromEntries(Object.entries(s.compare.models).map(([k, m]) => [k, m.running_psnr])),
    });
  }
  const again = playing && ui.loop.checked && ui.driver.value !== 'replay';
  stop();
  if (again) {
    ui.seed.value = String(episode.seed + 1);
    newEpisode().then(play);
  }
}

function play() {
  playing = true;
  ui.play.textContent = 'Pause';
  pump();
}

function stop() {
  playing = false;
  ui.play.textContent = 'Play';
}

async function startWorkers() {
  const lead = compare ? state.lead : 'dynadreamer';
  const dirs = { dynadreamer: 'weights/', storm: 'weights/storm/' };
  setStatus(compare ? 'fetching both models\' weights…' : 'fetching weights…');
  const weights = {};
  for (const key of compare ? [lead, other(lead)] : [lead]) weights[key] = await loadWeights(dirs[key]);
  setStatus('starting WebAssembly workers…');
  const init = async (key, label, strip, bev) => {
    const w = weights[key];
    const worker = startWorker('./sim-worker.js', label);
    const transfer = strip ? [strip] : [];
    const ready = await worker.call({
      type: 'init', config: w.config, wm: w.wm.slice(), actor: w.actor, egodyn: w.egodyn,
      inline: decoderCount === 0, strip, bev,
    }, 'ready', transfer);
    cards[key] = ready.card;
    return [worker, ready];
  };
  const strip = (key) => {
    if (!compare) return undefined;
    const canvas = $(`strip-${key}`);
    canvas.width = HORIZON * frameSize; canvas.height = frameSize;
    return canvas.transferControlToOffscreen();
  };
  const [leader, ready] = await init(lead, `${MODEL_NAMES[lead]} worker`, strip(lead), true);
  sim = leader;
  if (compare) {
    [follower] = await init(other(lead), `${MODEL_NAMES[other(lead)]} worker`, strip(other(lead)), false);
    follower.handle = (m) => { if (m.type === 'tick') onFollow(m); };
  }
  frameSize = ready.card.frameSize;
  decoders = [];
  for (let i = 0; i < decoderCount; i++) {
    const w = weights[lead];
    const d = startWorker('./decode-worker.js', 'decoder worker');
    await d.call({ type: 'init', config: w.config, wm: w.wm.slice() }, 'ready');
    d.handle = onFrames;
    decoders.push(d);
  }
  window.__stats.decoders = decoders.length;
  sim.handle = (m) => { if (m.type === 'tick') onTick(m); };
  return { ready, weights, lead };
}

function setupModeControls() {
  ui.mode.value = state.mode;
  ui.lead.value = state.lead;
  ui.lead.disabled = !compare;
  document.body.classList.toggle('compare', compare);
  // Another mode is another set of workers: the page reloads with the state in its URL (the
  // weights come from Cache Storage).
  ui.mode.onchange = () => { location.href = stateUrl({ ...currentState(), mode: ui.mode.value }); };
  ui.lead.onchange = () => { location.href = stateUrl({ ...currentState(), lead: ui.lead.value }); };
  if (compare) {
    for (const key of ['dynadreamer', 'storm']) {
      const c = cards[key];
      $(`name-${key}`).textContent = `${MODEL_NAMES[key]} (${c.variant}, ${c.envSteps} env steps${key === state.lead ? ', drives' : ', follows'})`;
      const row = $(`psnr-${key}`);
      row.replaceChildren();
      row.insertCell().textContent = 'PSNR (dB)';
      for (let k = 0; k < HORIZON; k++) row.insertCell().textContent = '–';
    }
  }
}

function setupRecordingControls() {
  ui.replay.onclick = async () => {
    if (ui.driver.value !== 'replay') {
      stop();
      while (simBusy || pending.size > 0) await new Promise((r) => setTimeout(r, 10));
      recording = (await sim.call({ type: 'recording' }, 'recording')).recording;
    }
    replayRecording = recording;
    replayOnEdit = false;
    ui.driver.value = 'replay';
    await newEpisode();
    play();
  };
  ui.saveRecording.onclick = async () => {
    const r = ui.driver.value === 'replay' ? replayRecording
      : (await sim.call({ type: 'recording' }, 'recording')).recording;
    const blob = new Blob([JSON.stringify(r)], { type: 'application/json' });
    const a = document.createElement('a');
    a.href = URL.createObjectURL(blob);
    a.download = `dynadreamer-${r.start.vehicle}-seed${r.start.seed}.json`;
    a.click();
    URL.revokeObjectURL(a.href);
  };
  ui.loadRecording.onchange = async () => {
    const file = ui.loadRecording.files[0];
    if (!file) return;
    try {
      replayRecording = JSON.parse(await file.text());
      replayOnEdit = false;
      ui.driver.value = 'replay';
      await newEpisode();
      play();
    } catch (e) {
      setStatus(`${file.name}: ${e.message}`);
      replayRecording = null;
      ui.driver.value = 'agent';
    }
  };
  ui.copyLink.onclick = async () => {
    const url = stateUrl(currentState());
    ui.link.value = url;
    ui.link.hidden = false;
    try { await navigator.clipboard.writeText(url); setStatus('link copied: it reproduces this episode'); } catch { ui.link.select(); setStatus('copy the link from the field'); }
  };
}

let editor = null;

// The editor's Apply: a new episode with the edited chassis; with `sameActions`, the episode
// so far is replayed on it (its seed and actions, the new spec), so θ̂ answers to the chassis
// alone and not to a different drive.
async function applyChassis({ sameActions = false } = {}) {
  replayOnEdit = false;
  if (sameActions && window.__stats.ticks > 0) {
    stop();
    while (simBusy || pending.size > 0) await new Promise((r) => setTimeout(r, 10));
    const driven = ui.driver.value === 'replay' ? replayRecording
      : (await sim.call({ type: 'recording' }, 'recording')).recording;
    replayRecording = { ...driven, start: { ...driven.start, spec: editor.customSpec() } };
    replayOnEdit = true;
    ui.driver.value = 'replay';
  }
  await newEpisode();
}

async function main() {
  for (let k = 1; k <= HORIZON; k++) {
    const o = document.createElement('option');
    o.value = String(k); o.textContent = String(k);
    if (k === 4) o.selected = true;
    ui.lookahead.appendChild(o);
  }
  const { ready, weights, lead } = await startWorkers();
  const first = ['Microlino', 'Fusorosa'];
  const names = [...first, ...ready.vehicles.filter((v) => !first.includes(v))];
  for (const name of names) {
    const o = document.createElement('option');
    o.value = name;
    o.textContent = first.includes(name) ? `${name} (zero-shot)` : name;
    ui.vehicle.appendChild(o);
  }
  ui.vehicle.value = names.includes(state.vehicle) ? state.vehicle : 'Microlino';
  ui.scenario.value = state.scenario;
  // Weights without an actor can only be driven by the expert (or you).
  const hasActor = Boolean(weights[lead].actor);
  if (!hasActor) ui.driver.querySelector('option[value="agent"]').disabled = true;
  ui.driver.value = state.driver && state.driver !== 'replay' ? state.driver : (hasActor ? 'agent' : 'expert');
  ui.seed.value = String(state.seed);
  if (params.get('speed')) ui.speed.value = params.get('speed');
  contextCanvases = makeCanvases($('context'), CONTEXT_FRAMES);
  imaginedCanvases = makeCanvases($('imagined'), HORIZON);
  setupModeControls();
  editor = await setupEditor({
    worker: sim, vehicle: () => ui.vehicle.value, initial: state.spec, onApply: applyChassis,
  });
  if (state.specError) setStatus(state.specError, true);

  await newEpisode();
  for (const b of [ui.play, ui.step, ui.restart, ui.copyLink]) b.disabled = false;
  ui.play.onclick = () => (playing ? stop() : play());
  ui.step.onclick = () => { stop(); pump(true); };
  ui.restart.onclick = () => newEpisode();
  ui.vehicle.onchange = () => { editor.forget(); newEpisode(); };
  ui.scenario.onchange = () => newEpisode();
  ui.driver.onchange = () => {
    replayOnEdit = false;
    if (ui.driver.value === 'replay') replayRecording = replayRecording ?? recording;
    newEpisode();
  };
  ui.seed.onchange = () => newEpisode();
  setupRecordingControls();
  window.__ready = true;
  const c = cards[lead];
  setStatus(`ready: ${c.variant} trained ${c.envSteps} env steps on ${c.scenario}; ${ui.vehicle.value} is ${first.includes(ui.vehicle.value) ? 'zero-shot' : 'in the training pool'}${compare ? '; compare mode' : ''}`);
  if (params.get('autoplay') === '1') play();
}

main().catch((error) => setStatus(String(error?.message ?? error), true));
