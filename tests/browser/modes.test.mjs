// The demo's modes in headless Chromium, each from its own URL:
// - compare: DynaDreamer and STORM imagine the same episode, two strips of 16 frames each, the
//   two workers' worlds identical every tick, a running imagination PSNR for each;
// - editor: the Microlino as specified (no randomisation) driven by the agent, θ̂'s mass at
//   5 s; then the mass × 1.5, applied with the same actions replayed: θ̂'s mass at 5 s after
//   the restart is over 5 % higher; a bad value is refused naming its field and
//   the page goes on;
// - keyboard: held keys throttle and steer the ego (not while a form field has focus);
// - replay: an agent episode replayed from its recording drives to the same world fingerprint;
// - a link copied from the page reproduces the state.
// Fails on any console error or request outside the origin. Prints the tick rates, and saves a
// screenshot of each mode.
// Usage: node modes.test.mjs [--out DIR] [--ticks N] [--compare-episodes N]
import assert from 'node:assert/strict';
import { mkdirSync } from 'node:fs';
import { resolve } from 'node:path';
import { arg, launch, measureRate, playUntil } from './harness.mjs';

const out = resolve(arg('out', 'target/browser'));
const ticks = Number(arg('ticks', 30));
const compareEpisodes = Number(arg('compare-episodes', 0));
mkdirSync(out, { recursive: true });
const report = {};

const { open, close, problems } = await launch();
try {
  // ---------- compare ----------
  {
    const page = await open('?speed=max&mode=compare&vehicle=Microlino&seed=0', { width: 1400, height: 1400 });
    const rate = await measureRate(page, ticks);
    const s = await page.evaluate(() => window.__stats);
    assert.equal(s.mode, 'compare');
    assert.ok(s.compare, 'compare read-outs');
    assert.equal(s.compare.same_world, true, 'both workers drive the same world');
    for (const key of ['dynadreamer', 'storm']) {
      const m = s.compare.models[key];
      assert.equal(m.frames, 16, `${key}: a strip of 16 frames`);
      assert.ok(Number.isFinite(m.running_psnr) && m.running_psnr > 5, `${key}: running PSNR ${m.running_psnr}`);
      assert.ok(m.psnr_by_lookahead.filter((x) => x != null).length === 16, `${key}: all 16 look-aheads scored`);
    }
    const cells = await page.evaluate(() => ['dynadreamer', 'storm'].map((k) => document.querySelectorAll(`#psnr-${k} td`).length));
    assert.deepEqual(cells, [17, 17], 'a PSNR row of 16 under each strip');
    await page.screenshot({ path: `${out}/demo-compare.png`, fullPage: true });
    report.compare = { ticks_per_sec: Number(rate.toFixed(2)), running_psnr: Object.fromEntries(Object.entries(s.compare.models).map(([k, m]) => [k, m.running_psnr])) };
    if (compareEpisodes > 0) {
      // Whole episodes, each to its end: the running PSNR each model ends an episode with.
      await page.evaluate(() => { window.__stats.episode_psnr = []; });
      const episodes = await page.evaluate(() => window.__stats.episodes);
      await page.click('#restart');
      await page.waitForFunction((n) => window.__stats.episodes > n, episodes);
      await page.click('#play');
      await page.waitForFunction((n) => window.__stats.episode_psnr.length >= n, compareEpisodes, { timeout: 3_600_000, polling: 200 });
      await page.click('#play');
      report.compare.episodes = await page.evaluate(() => window.__stats.episode_psnr);
    }
    await page.close();
  }

  // ---------- chassis editor ----------
  {
    const page = await open('?speed=max&vehicle=Microlino&seed=0&driver=agent&mode=single');
    const massAt5s = async () => {
      const s = await playUntil(page, () => window.__stats.theta_hat_5s !== null || window.__stats.end !== null);
      assert.ok(s.theta_hat_5s, `the episode lasts 5 s (ended: ${s.end})`);
      return [s.theta_hat_5s[0], s.theta_true[0]];
    };
    const apply = async () => {
      const episodes = await page.evaluate(() => window.__stats.episodes);
      await page.click('#editor-apply');
      await page.waitForFunction((n) => window.__stats.editor?.applied && window.__stats.episodes > n, episodes, { timeout: 60_000 });
    };
    // The fleet Microlino as it is (Apply without changes: no randomisation), then heavier.
    await apply();
    const [before, trueBefore] = await massAt5s();
    const mass = Number(await page.inputValue('#edit-mass'));
    await page.fill('#edit-mass', String(1.5 * mass));
    // The agent would drive the heavier car differently, and θ̂ at 5 s depends on the driving
    // as much as on the chassis (results/demo/README.md): the same actions are replayed on it.
    await page.check('#editor-same-actions');
    await apply();
    const [after, trueAfter] = await massAt5s();
    const replayed = await page.evaluate(() => window.__stats.driver);
    assert.equal(replayed, 'replay', 'the edited chassis drives the recorded actions');
    assert.ok(Math.abs(trueAfter / trueBefore - 1.5) < 1e-3, `θ*'s mass ×1.5: ${trueBefore} → ${trueAfter}`);
    assert.ok(after > 1.05 * before, `θ̂'s mass at 5 s rises by more than 5 %: ${before} → ${after}`);
    await page.screenshot({ path: `${out}/demo-editor.png`, fullPage: true });
    // A bad value is refused with its field's name, and the page goes on.
    await page.fill('#edit-lf_share', '1.4');
    await page.click('#editor-apply');
    await page.waitForFunction(() => window.__stats.editor?.refused);
    const refused = await page.evaluate(() => window.__stats.editor.refused);
    assert.ok(refused.includes('lf_share'), refused);
    assert.ok(await page.evaluate(() => !document.querySelector('#status').classList.contains('error')));
    await page.uncheck('#editor-same-actions');
    const episodes = await page.evaluate(() => window.__stats.episodes);
    await page.selectOption('#driver', 'agent');
    await page.waitForFunction((n) => window.__stats.episodes > n, episodes);
    const t = await page.evaluate(() => window.__stats.ticks);
    await playUntil(page, (n) => window.__stats.ticks >= n, t + 3);
    report.editor = { mass_hat_5s: [before, after], mass_true: [trueBefore, trueAfter], refused };
    await page.close();
  }

  // ---------- keyboard ----------
  {
    const page = await open('?speed=1&vehicle=Microlino&scenario=highway&seed=2&driver=you&mode=single');
    await page.click('#bev');
    await page.click('#play');
    await page.keyboard.down('ArrowUp');
    await page.waitForFunction(() => window.__stats.step >= 14, null, { timeout: 60_000 });
    const throttled = await page.evaluate(() => window.__stats.action);
    await page.keyboard.up('ArrowUp');
    // The action after `key` has been held for 4 more steps.
    const heldAction = async (key) => {
      await page.keyboard.down(key);
      const from = await page.evaluate(() => window.__stats.step);
      await page.waitForFunction((n) => window.__stats.step >= n + 4, from, { timeout: 60_000 });
      const action = await page.evaluate(() => window.__stats.action);
      await page.keyboard.up(key);
      return action;
    };
    const steered = await heldAction('KeyA');
    // Keys typed into a form field do not drive.
    await page.focus('#seed');
    const typed = await heldAction('KeyD');
    await page.click('#play');
    assert.ok(throttled[0] > 0.9, `held ↑ throttles: ${throttled}`);
    assert.ok(steered[1] > 0.1, `held A steers left: ${steered}`);
    assert.ok(typed[1] <= steered[1], `D typed into the seed field does not steer right harder: ${typed} after ${steered}`);
    assert.ok(typed[1] < steered[1] + 1e-6 && typed[1] >= 0, `the wheel recentres by itself: ${typed}`);
    await page.screenshot({ path: `${out}/demo-keyboard.png`, fullPage: true });
    report.keyboard = { throttled, steered, typed };
    await page.close();
  }

  // ---------- replay and links ----------
  {
    const page = await open('?speed=max&vehicle=Fusorosa&seed=4&driver=agent&mode=single');
    await playUntil(page, () => window.__stats.step >= 40 || window.__stats.end !== null);
    // A tick in flight at the pause lands too; then the episode is what was recorded.
    await page.waitForTimeout(1000);
    const recorded = await page.evaluate(() => window.__stats.fingerprint);
    await page.click('#replay');
    await page.waitForFunction(() => window.__stats.replay !== null, null, { timeout: 300_000 });
    const replay = await page.evaluate(() => window.__stats.replay);
    assert.equal(replay.identical, true, `replay: ${JSON.stringify(replay)}`);
    assert.equal(replay.expected, recorded, 'the recording ends on the episode\'s fingerprint');
    await page.screenshot({ path: `${out}/demo-replay.png`, fullPage: true });
    // The address bar holds the state: opening it again starts the same episode.
    await page.selectOption('#driver', 'expert');
    await page.waitForFunction(() => window.__stats.driver === 'expert');
    await page.click('#copy-link');
    const link = await page.inputValue('#link');
    const seed = await page.inputValue('#seed');
    assert.ok(link.includes('driver=expert') && link.includes('vehicle=Fusorosa') && link.includes(`seed=${seed}`), link);
    const first = await playUntil(page, () => window.__stats.fingerprints[10] !== undefined);
    const again = await open(link.slice(link.indexOf('?')));
    const second = await playUntil(again, () => window.__stats.fingerprints[10] !== undefined);
    assert.ok(first.fingerprints[10] && second.fingerprints[10], 'fingerprints at step 10');
    assert.equal(second.fingerprints[10], first.fingerprints[10], 'the link reproduces the episode');
    report.replay = { ...replay, link };
    await again.close();
    await page.close();
  }

  assert.deepEqual(problems, [], 'no console errors, failed or outside requests');
  console.log(JSON.stringify(report, null, 1));
  console.log('test result: ok. 4 passed; 0 failed (headless Chromium: compare, editor, keyboard, replay)');
} finally {
  await close();
}
