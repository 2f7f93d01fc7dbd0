// A decoder worker: the world model's BEV decoder alone, turning a tick's imagined latents into
// RGBA frames while the simulation worker computes the next tick.
import init, { FrameDecoder } from './pkg/dynadreamer_web.js';

let decoder = null;

self.onmessage = async (event) => {
  const m = event.data;
  try {
    if (m.type === 'init') {
      await init();
      decoder = new FrameDecoder(m.config, m.wm);
      self.postMessage({ type: 'ready' });
    } else if (m.type === 'decode') {
      const t0 = performance.now();
      const frames = decoder.decode(m.latents);
      self.postMessage(
        { type: 'frames', id: m.id, part: m.part, frames, ms: performance.now() - t0 },
        [frames.buffer],
      );
    }
  } catch (error) {
    self.postMessage({ type: 'error', during: m.type, message: String(error?.message ?? error) });
  }
};
