// Compare mode's tick rate in headless Chromium, and each worker's milliseconds by phase.
// Usage: node compare-rate.mjs [TICKS] (default 100; the rate counts from the 10th tick).
import { launch, measureRate } from './harness.mjs';
const { open, close } = await launch();
const page = await open('?speed=max&mode=compare&vehicle=Microlino&seed=0', { width: 1400, height: 1400 });
const rate = await measureRate(page, Number(process.argv[2] ?? 100));
const s = await page.evaluate(() => window.__stats.compare);
console.log(`compare mode: ${rate.toFixed(2)} ticks/s; ms by phase:`, JSON.stringify(Object.fromEntries(Object.entries(s.models).map(([k, m]) => [k, Object.fromEntries(Object.entries(m.timing).map(([p, v]) => [p, Number(v.toFixed(1))]))]))));
await close();
