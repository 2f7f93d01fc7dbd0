// The simulation worker: the demo session (simulator, ego-dynamics identification, world model,
// actor) in WebAssembly. Each `step` answers one tick; with decoder workers beside it, the
// imagined latents travel back undecoded so decoding overlaps the next tick.
import init, { Demo, vehicleNames } from './pkg/dynadreamer_web.js';

let demo = null;

function reply(message, transfer = []) {
  self.postMessage(message, transfer);
}

const handlers = {
  async init({ config, wm, actor, egodyn, inline }) {
    await init();
    demo = new Demo(config, wm, actor, egodyn);
    demo.setDecodeInline(inline);
    reply({ type: 'ready', vehicles: vehicleNames(), frameSize: demo.frameSize() });
  },
  reset({ scenario, vehicle, seed, horizon, driver }) {
    demo.setDriver(driver);
    demo.reset(scenario, vehicle, seed, horizon);
    reply({ type: 'reset', driver: demo.driver() });
  },
  step({ id }) {
    const t = demo.step();
    const bev = t.bev();
    const latents = t.imaginedLatents();
    const imagined = t.imagined();
    const tick = {
      type: 'tick',
      id,
      bev,
      latents,
      imagined,
      count: t.imaginedCount(),
      thetaHat: Array.from(t.thetaHat()),
      thetaTrue: Array.from(t.thetaTrue()),
      ego: Array.from(t.ego()),
      egoPredicted: Array.from(t.egoPredicted()),
      action: Array.from(t.action()),
      reward: t.reward(),
      rewardTerms: Array.from(t.rewardTerms()),
      end: t.end() ?? null,
      step: t.step(),
      vehicle: t.vehicle(),
      timing: Array.from(t.timing()),
    };
    t.free();
    reply(tick, [bev.buffer, latents.buffer, imagined.buffer]);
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
