// A simulation worker: one set of weights (simulator, ego-dynamics identification, world
// model, actor) in WebAssembly. Each `step` answers one tick. Who picks the action:
//   agent | expert  the session itself;
//   you             the held keys the page sends, smoothed by the keyboard driver;
//   replay          the recording's actions, one per tick;
//   follow          the action the page sends (compare mode: the driving model's).
// With decoder workers beside it the imagined latents travel back undecoded; with a strip
// canvas (compare mode) the frames are decoded and drawn here, and never leave wasm memory.
import init, {
  Demo, Keyboard, vehicleNames, vehicleSpec, parseVehicleSpec, chassisEdit, applyChassisEdit,
  specTheta, checkRecording,
} from './pkg/dynadreamer_web.js';

let demo = null;
let keyboard = null;
let mode = 'agent';
let replay = null; // the recording being replayed, and how far
let stripContext = null;
let sendBev = true;

function reply(message, transfer = []) {
  self.postMessage(message, transfer);
}

const handlers = {
  async init({ config, wm, actor, egodyn, inline, strip, bev }) {
    await init();
    demo = new Demo(config, wm, actor, egodyn);
    demo.setDecodeInline(inline);
    if (strip) stripContext = strip.getContext('2d');
    sendBev = bev !== false;
    reply({ type: 'ready', vehicles: vehicleNames(), card: demo.card() });
  },
  reset({ start, driver, recording }) {
    demo.setDriver(driver === 'agent' || driver === 'expert' ? driver : 'given');
    demo.reset(start);
    mode = driver;
    keyboard = new Keyboard();
    replay = driver === 'replay' ? { recording: checkRecording(recording), next: 0 } : null;
    reply({ type: 'reset', driver: demo.driver() });
  },
  step({ id, keys, action }) {
    let t;
    let replayDone = false;
    if (mode === 'you') {
      const [acc, steer] = keyboard.update(keys, 0.1);
      t = demo.stepWith(acc, steer);
    } else if (mode === 'replay') {
      const { actions } = replay.recording;
      if (replay.next >= actions.length) throw new Error('the recording has no more actions');
      const [acc, steer] = actions[replay.next];
      replay.next += 1;
      replayDone = replay.next === actions.length;
      t = demo.stepWith(acc, steer);
    } else if (mode === 'follow') {
      t = demo.stepWith(action[0], action[1]);
    } else {
      t = demo.step();
    }
    const readout = t.readout();
    const drawn = stripContext ? t.drawStrip(stripContext) : 0;
    const bev = sendBev ? t.bev() : new Uint8Array(0);
    const latents = stripContext ? new Float32Array(0) : t.imaginedLatents();
    const imagined = stripContext ? new Uint8Array(0) : t.imagined();
    t.free();
    reply({
      type: 'tick', id, ...readout, count: readout.imaginedCount, drawn, bev, latents, imagined,
      fingerprint: demo.fingerprint(), replayDone,
      replayExpected: replayDone ? replay.recording.fingerprint : null,
    }, [bev.buffer, latents.buffer, imagined.buffer]);
  },
  recording() {
    reply({ type: 'recording', recording: demo.recording() });
  },
  // A vehicle spec for the editor: a fleet vehicle by name, a file's text, or a spec object,
  // with the editor's values applied when given; errors name the field.
  spec({ name, text, base, edit }) {
    const original = text != null ? parseVehicleSpec(text) : base ?? vehicleSpec(name);
    const spec = edit ? applyChassisEdit(original, edit) : original;
    reply({ type: 'spec', original, spec, edit: chassisEdit(original), theta: Array.from(specTheta(spec)) });
  },
};

self.onmessage = async (event) => {
  const message = event.data;
  try {
    await handlers[message.type](message);
  } catch (error) {
    reply({ type: 'error', during: message.type, message: String(error?.message ?? error) });
  }
};
