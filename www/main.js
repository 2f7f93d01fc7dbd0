// The page: loads the exported weights once (Cache Storage), starts the simulation worker and
// the decoder workers, and pipelines ticks: while the decoders turn tick t's imagined latents
// into frames, the simulation worker already computes tick t + 1. The page thread only draws.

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

const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
const ui = {
  vehicle: $('vehicle'), scenario: $('scenario'), driver: $('driver'), seed: $('seed'),
  play: $('play'), step: $('step'),
  restart: $('restart'), speed: $('speed'), overlay: $('overlay'), lookahead: $('lookahead'),
  loop: $('loop'), status: $('status'), bev: $('bev'), caption: $('bev-caption'),
};

window.__ready = false;
window.__stats = {
  ticks: 0, ticks_per_sec: 0, imagined_frames: 0, theta_hat: [], theta_true: [], episodes: 0,
  step: 0, end: null, decoders: 0, theta_rel_err_5s: null, errors: [], driver: null,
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

async function loadWeights() {
  const configResponse = await fetch('weights/config.json', { cache: 'no-cache' });
  if (!configResponse.ok) throw new Error(`weights/config.json: HTTP ${configResponse.status}`);
  const config = await configResponse.text();
  // A new export (another config) gets a new cache; older ones are dropped.
  let hash = 0;
  for (const c of config) hash = (hash * 31 + c.charCodeAt(0)) >>> 0;
  const name = `dynadreamer-weights-${hash.toString(16)}`;
  let cache = null;
  if (self.caches) {
    try {
      for (const key of await caches.keys()) {
        if (key.startsWith('dynadreamer-weights-') && key !== name) await caches.delete(key);
      }
      cache = await caches.open(name);
    } catch { cache = null; } // e.g. an insecure origin: plain fetches then
  }
  const card = JSON.parse(config);
  const [wm, actor, egodyn] = await Promise.all([
    fetchBytes(cache, 'weights/wm.safetensors'),
    fetchBytes(cache, 'weights/actor.safetensors').catch(() => null),
    card.egodyn ? fetchBytes(cache, 'weights/egodyn.safetensors') : null,
  ]);
  return { config, card, wm, actor, egodyn };
}

// ---------- workers ----------

function startWorker(url) {
  const worker = new Worker(new URL(url, import.meta.url), { type: 'module' });
  // Replies someone awaits (`call`) go to them; everything else to `worker.handle`.
  worker.waiters = {};
  worker.onmessage = (event) => {
    const m = event.data;
    if (m.type === 'error') {
      setStatus(`${url} (${m.during}): ${m.message}`, true);
      stop();
      return;
    }
    const waiter = worker.waiters[m.type];
    if (waiter) {
      delete worker.waiters[m.type];
      waiter(m);
    } else {
      worker.handle?.(m);
    }
  };
  worker.onerror = (event) => setStatus(`${url}: ${event.message}`, true);
  worker.call = (message, reply, transfer = []) => new Promise((resolve) => {
    worker.waiters[reply] = resolve;
    worker.postMessage(message, transfer);
  });
  return worker;
}

const requested = params.get('decoders');
const decoderCount = requested !== null
  ? Math.max(0, Math.min(4, Number(requested)))
  : 2;
let sim = null;
let decoders = [];
let frameSize = 64;

// ---------- pipelined ticks ----------

let playing = false;
let simBusy = false;
let nextId = 0;
let lastSent = 0;
let episodeOver = false;
let episodeClosed = false;
const pending = new Map(); // id -> { tick, parts, frames }
let rendered = -1;
let renderTimes = [];
let history = []; // imagined strips of recent ticks, newest last
let contextFrames = [];
let episode = { ret: 0, steps: 0, seed: 0 };
let thetaSeries = null;
let egoSeries = null;

function interval() {
  const speed = ui.speed.value;
  return speed === 'max' ? 0 : 1000 * STEP_SECONDS / Number(speed);
}

function decodingBacklog() {
  let n = 0;
  for (const p of pending.values()) if (p.parts > 0) n += 1;
  return n;
}

function pump(single = false) {
  if (!sim || simBusy || episodeOver) return;
  if (!single && !playing) return;
  if (decodingBacklog() > 1) return; // the decoders set the pace
  const wait = lastSent + interval() - performance.now();
  if (!single && wait > 0) { setTimeout(() => pump(), wait); return; }
  simBusy = true;
  lastSent = performance.now();
  const id = nextId++;
  sim.postMessage({ type: 'step', id });
}

function onTick(t) {
  simBusy = false;
  if (t.end) episodeOver = true;
  const entry = { tick: t, parts: 0, frames: [] };
  pending.set(t.id, entry);
  const latent = t.count > 0 ? t.latents.length / t.count : 0;
  if (t.count > 0 && t.latents.length > 0) {
    // Split the strip across the decoders, whole frames each.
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

function onFrames(m) {
  const entry = pending.get(m.id);
  if (!entry) return;
  entry.frames[m.part] = m.frames;
  entry.parts -= 1;
  flush();
  pump();
}

function flush() {
  // Ticks are drawn in order, each once its frames are all back.
  for (;;) {
    const entry = pending.get(rendered + 1);
    if (!entry || entry.parts > 0) break;
    pending.delete(rendered + 1);
    rendered += 1;
    render(entry.tick, entry.frames);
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

function render(t, parts) {
  const real = toImage(t.bev);
  const imagined = splitFrames(parts, t.count);
  const ctx = ui.bev.getContext('2d');
  ctx.putImageData(real, 0, 0);
  // The imagined frame for "now" was made `k` ticks ago, k − 1 steps into its strip.
  const k = Number(ui.lookahead.value);
  const then = history[history.length - k];
  const overlay = ui.overlay.checked && then && then[k - 1];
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
  s.imagined_frames = imagined.length;
  s.theta_hat = t.thetaHat;
  s.theta_true = t.thetaTrue;
  s.step = t.step;
  s.end = t.end;
  s.vehicle = t.vehicle;
  s.timing = Object.fromEntries(PHASES.map((p, i) => [p, t.timing[i]]));
  if (t.step === Math.round(5 / STEP_SECONDS) && rel.length) {
    s.theta_rel_err_5s = Object.fromEntries(THETA.map(([n], i) => [n, rel[i]]));
    s.theta_mean_abs_rel_err_5s = rel.reduce((a, r) => a + Math.abs(r), 0) / rel.length;
    s.combination_rel_err_5s = Object.fromEntries(COMBINATIONS.map(([n, , of]) =>
      [n, (of(t.thetaHat) - of(t.thetaTrue)) / of(t.thetaTrue)]));
  }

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
    ['vehicle', t.vehicle], ['scenario', ui.scenario.value], ['driver', window.__stats.driver],
    ['seed', String(episode.seed)],
    ['step', `${t.step} (${time.toFixed(1)} s)`], ['return', episode.ret.toFixed(2)],
    ['action', `acc ${t.action[0].toFixed(2)}, steer ${t.action[1].toFixed(2)}`],
    ['outcome', t.end ?? 'driving'],
    ['mean |θ̂ error| at 5 s', s.theta_mean_abs_rel_err_5s == null ? '–' : `${(100 * s.theta_mean_abs_rel_err_5s).toFixed(1)} %`],
  ]);
  fillTable('reward-table', REWARD_TERMS.map((name, i) => [name, t.rewardTerms[i].toFixed(3)]));
  fillTable('speed-table', [
    ['ticks per second', rate.toFixed(1)],
    ['decoder workers', String(decoders.length)],
    ...PHASES.map((p, i) => [`${p} (ms)`, t.timing[i].toFixed(1)]),
  ]);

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

async function newEpisode() {
  stop();
  // Let ticks in flight land before the session is replaced.
  while (simBusy || pending.size > 0) await new Promise((r) => setTimeout(r, 10));
  episodeOver = false;
  episodeClosed = false;
  pending.clear();
  nextId = 0;
  rendered = -1;
  history = [];
  contextFrames = [];
  renderTimes = [];
  episode = { ret: 0, steps: 0, seed: Number(ui.seed.value) || 0 };
  thetaSeries = Array.from({ length: 10 }, () => []);
  egoSeries = Array.from({ length: 5 }, () => []);
  makePlots();
  window.__stats.theta_rel_err_5s = null;
  window.__stats.theta_mean_abs_rel_err_5s = null;
  window.__stats.combination_rel_err_5s = null;
  window.__stats.end = null;
  const started = await sim.call({
    type: 'reset', scenario: ui.scenario.value, vehicle: ui.vehicle.value, seed: episode.seed, horizon: HORIZON,
    driver: ui.driver.value,
  }, 'reset');
  // Who drives, as the session reports it.
  window.__stats.driver = started.driver;
  window.__stats.episodes += 1;
  setStatus(`${ui.vehicle.value} on ${ui.scenario.value}, seed ${episode.seed}, driven by the ${started.driver}`);
}

function endOfEpisode() {
  if (episodeClosed) return;
  episodeClosed = true;
  setStatus(`episode over (${window.__stats.end}) after ${episode.steps} steps, return ${episode.ret.toFixed(1)}`);
  const again = playing && ui.loop.checked;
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

async function main() {
  for (let k = 1; k <= HORIZON; k++) {
    const o = document.createElement('option');
    o.value = String(k); o.textContent = String(k);
    if (k === 4) o.selected = true;
    ui.lookahead.appendChild(o);
  }
  setStatus('fetching weights…');
  const w = await loadWeights();
  setStatus('starting WebAssembly workers…');
  sim = startWorker('./sim-worker.js');
  const inline = decoderCount === 0;
  const ready = await sim.call({
    type: 'init', config: w.config, wm: w.wm.slice(), actor: w.actor, egodyn: w.egodyn, inline,
  }, 'ready');
  frameSize = ready.frameSize;
  decoders = [];
  for (let i = 0; i < decoderCount; i++) {
    const d = startWorker('./decode-worker.js');
    await d.call({ type: 'init', config: w.config, wm: w.wm.slice() }, 'ready');
    d.handle = onFrames;
    decoders.push(d);
  }
  window.__stats.decoders = decoders.length;
  sim.handle = (m) => { if (m.type === 'tick') onTick(m); };
  const first = ['Microlino', 'Fusorosa'];
  const names = [...first, ...ready.vehicles.filter((v) => !first.includes(v))];
  for (const name of names) {
    const o = document.createElement('option');
    o.value = name;
    o.textContent = first.includes(name) ? `${name} (zero-shot)` : name;
    ui.vehicle.appendChild(o);
  }
  ui.vehicle.value = params.get('vehicle') ?? 'Microlino';
  ui.scenario.value = params.get('scenario') ?? 'urban';
  // Weights without an actor can only be driven by the expert.
  if (!w.actor) ui.driver.querySelector('option[value="agent"]').disabled = true;
  ui.driver.value = params.get('driver') ?? (w.actor ? 'agent' : 'expert');
  ui.seed.value = params.get('seed') ?? '0';
  if (params.get('speed')) ui.speed.value = params.get('speed');
  contextCanvases = makeCanvases($('context'), CONTEXT_FRAMES);
  imaginedCanvases = makeCanvases($('imagined'), HORIZON);

  await newEpisode();
  for (const b of [ui.play, ui.step, ui.restart]) b.disabled = false;
  ui.play.onclick = () => (playing ? stop() : play());
  ui.step.onclick = () => { stop(); pump(true); };
  ui.restart.onclick = () => newEpisode();
  ui.vehicle.onchange = () => newEpisode();
  ui.scenario.onchange = () => newEpisode();
  ui.driver.onchange = () => newEpisode();
  ui.seed.onchange = () => newEpisode();
  window.__ready = true;
  setStatus(`ready: ${w.card.wm.variant} trained ${w.card.env_steps} env steps on ${w.card.scenario}; ${ui.vehicle.value} is ${first.includes(ui.vehicle.value) ? 'zero-shot' : 'in the training pool'}`);
  if (params.get('autoplay') === '1') play();
}

main().catch((error) => setStatus(String(error?.message ?? error), true));
