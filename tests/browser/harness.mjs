// What every browser test shares: the static server, headless Chromium, and a page that
// records every console error or warning, page error, failed request and request outside the
// origin into `problems`.
import { chromium } from 'playwright-core';
import { serve } from '../../scripts/serve.mjs';

export const arg = (name, fallback) => {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? process.argv[i + 1] : fallback;
};

export async function launch() {
  const server = await serve(0);
  const origin = `http://127.0.0.1:${server.address().port}`;
  const executablePath = process.env.CHROMIUM ?? '/usr/bin/chromium';
  const browser = await chromium.launch({ executablePath, args: ['--no-sandbox'] });
  const problems = [];
  const open = async (query, viewport = { width: 1400, height: 1000 }) => {
    const page = await browser.newPage({ viewport });
    page.on('console', (m) => { if (m.type() === 'error' || m.type() === 'warning') problems.push(`console ${m.type()}: ${m.text()}`); });
    page.on('pageerror', (e) => problems.push(`page error: ${e.message}`));
    page.on('response', (r) => { if (r.status() >= 400) problems.push(`HTTP ${r.status()}: ${r.url()}`); });
    page.on('requestfailed', (r) => problems.push(`request failed: ${r.url()}`));
    page.on('request', (r) => { if (!r.url().startsWith(origin) && !r.url().startsWith('blob:')) problems.push(`request outside the origin: ${r.url()}`); });
    await page.goto(`${origin}/${query}`);
    await page.waitForFunction(() => window.__ready === true, null, { timeout: 180_000 });
    return page;
  };
  const close = async () => { await browser.close(); server.close(); };
  return { open, close, problems, origin };
}

// Plays until `when(stats)` holds (evaluated in the page), then pauses.
export async function playUntil(page, when, arg = null, timeout = 300_000) {
  await page.click('#play');
  await page.waitForFunction(when, arg, { timeout, polling: 20 });
  if (await page.evaluate(() => document.querySelector('#play').textContent === 'Pause')) await page.click('#play');
  return page.evaluate(() => window.__stats);
}

// Ticks per second between the 10th tick from now and `ticks` ticks from now (warm workers).
export async function measureRate(page, ticks) {
  const start = await page.evaluate(() => window.__stats.ticks);
  await page.click('#play');
  await page.waitForFunction((n) => window.__stats.ticks >= n, start + 10, { timeout: 180_000, polling: 10 });
  const warm = await page.evaluate(() => [window.__stats.ticks, performance.now()]);
  await page.waitForFunction((n) => window.__stats.ticks >= n, start + ticks, { timeout: 600_000, polling: 10 });
  const done = await page.evaluate(() => [window.__stats.ticks, performance.now()]);
  await page.click('#play');
  return (done[0] - warm[0]) / ((done[1] - warm[1]) / 1000);
}
