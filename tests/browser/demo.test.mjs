// The demo page in headless Chromium: serves www/ on 127.0.0.1, opens the page, selects the
// Microlino, plays 100 ticks, and checks that nothing logged an error, the BEV canvas is not
// blank, the imagined strip has 16 decoded frames, the θ̂ table shows numbers (and the
// combinations table their ratios), and a reload takes
// the weights from the cache. Prints the measured tick rate and θ̂'s error at 5 s, and saves a
// screenshot.
// Usage: node demo.test.mjs [--screenshot FILE] [--ticks N] [--decoders N] [--vehicle NAME]
//        [--driver agent|expert]
// (modes.test.mjs drives the compare mode, the chassis editor, the keyboard and replays.)
import assert from 'node:assert/strict';
import { mkdirSync } from 'node:fs';
import { dirname, resolve } from 'node:path';
import { arg, launch, measureRate } from './harness.mjs';

const screenshot = resolve(arg('screenshot', 'target/browser/demo.png'));
const ticks = Number(arg('ticks', 100));
const decoders = arg('decoders', null);
const vehicle = arg('vehicle', 'Microlino');
const driver = arg('driver', null);

const { open, close, problems } = await launch();
try {
  const t0 = Date.now();
  const page = await open(`?speed=max${decoders === null ? '' : `&decoders=${decoders}`}${driver === null ? '' : `&driver=${driver}`}`);
  const loadSeconds = (Date.now() - t0) / 1000;
  await page.selectOption('#vehicle', vehicle);
  await page.waitForFunction((v) => document.querySelector('#status').textContent.startsWith(v), vehicle, { timeout: 60_000 });
  const start = await page.evaluate(() => window.__stats.ticks);
  // The rate counts from the 10th tick, once workers and caches are warm.
  const rate = await measureRate(page, ticks);

  const stats = await page.evaluate(() => window.__stats);
  const blank = await page.evaluate(() => {
    const spread = (canvas) => {
      const d = canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data;
      let lo = 255, hi = 0;
      for (let i = 0; i < d.length; i += 4) { const v = d[i] + d[i + 1] + d[i + 2]; lo = Math.min(lo, v); hi = Math.max(hi, v); }
      return hi - lo;
    };
    return {
      bev: spread(document.querySelector('#bev')),
      imagined: [...document.querySelectorAll('#imagined canvas')].map(spread),
    };
  });
  // Both tables in one read, so that they show the same tick.
  const [theta, combinations] = await page.evaluate(() => ['theta-table', 'combination-table'].map((id) =>
    [...document.querySelectorAll(`#${id} tbody tr`)].map((r) => [...r.cells].map((c) => c.textContent))));
  mkdirSync(dirname(screenshot), { recursive: true });
  await page.screenshot({ path: screenshot, fullPage: true });

  // Weights are fetched once: a reload takes them from Cache Storage, not the network.
  const weightRequests = [];
  page.on('request', (r) => { if (r.url().endsWith('.safetensors')) weightRequests.push(r.url()); });
  await page.reload();
  await page.waitForFunction(() => window.__ready === true, null, { timeout: 180_000 });
  assert.deepEqual(weightRequests, [], 'a reload fetches no weights');

  assert.deepEqual(problems, [], 'no console errors, failed or outside requests');
  assert.ok(stats.ticks >= start + ticks, `${stats.ticks} ticks`);
  assert.equal(stats.vehicle, vehicle);
  if (driver !== null) assert.equal(stats.driver, driver);
  assert.ok(blank.bev > 30, `the BEV canvas is not blank (spread ${blank.bev})`);
  assert.equal(blank.imagined.length, 16, 'the imagined strip has 16 frames');
  assert.equal(stats.imagined_frames, 16);
  assert.ok(blank.imagined.every((s) => s > 30), `imagined frames are decoded images (spreads ${blank.imagined})`);
  assert.equal(theta.length, 7, 'seven chassis parameters');
  for (const [name, hat, truth] of theta) {
    assert.ok(Number.isFinite(Number(hat)) && Number(hat) > 0, `θ̂ of ${name} is a number: ${hat}`);
    assert.ok(Number.isFinite(Number(truth)) && Number(truth) > 0, `θ* of ${name} is a number: ${truth}`);
  }
  // The combinations shown are the ratios of the θ̂ and θ* rows above, not numbers of their own
  // (rows of θ: m, I_z, l_f, l_r, C_f, C_r, δ_max; the θ table rounds l_f and l_r to 1 cm, hence the 3 % slack).
  assert.equal(combinations.length, 4, 'four identifiable combinations');
  const value = (rows, k, col) => Number(rows[k][col]);
  const ratios = [(t) => t[4] / t[0], (t) => t[5] / t[0], (t) => t[2] * t[4] / t[1], (t) => t[3] * t[5] / t[1]];
  for (const col of [1, 2]) {
    const t = theta.map((_, k) => value(theta, k, col));
    ratios.forEach((of, k) => {
      const expected = of(t);
      assert.ok(Math.abs(value(combinations, k, col) - expected) <= 0.051 + 0.03 * expected,
        `${combinations[k][0]} column ${col}: ${combinations[k][col]} against ${expected}`);
    });
  }
  console.log(JSON.stringify({
    ticks_per_sec: Number(rate.toFixed(2)), page_ticks_per_sec: Number(stats.ticks_per_sec.toFixed(2)),
    vehicle, driver: stats.driver, decoders: stats.decoders, load_seconds: loadSeconds, timing_ms: stats.timing,
    theta_rel_err_5s: stats.theta_rel_err_5s, theta_mean_abs_rel_err_5s: stats.theta_mean_abs_rel_err_5s,
    combination_rel_err_5s: stats.combination_rel_err_5s,
    screenshot,
  }, null, 1));
  console.log(`browser test: ok, ${rate.toFixed(1)} ticks/s in headless Chromium with the 16-frame imagined strip`);
  console.log('test result: ok. 1 passed; 0 failed (headless Chromium)');
} finally {
  await close();
}
