// Browser check of the panel's "Haptic device" box while a haptic device drives a vehicle
// (`aerotouch-ground haptic … --panel ADDR`): the box appears, says the device is engaged,
// and its figures (f_d asked, handle, felt force, W, samples) are numbers that move.
//
//   node web/tests/haptic.mjs --url http://127.0.0.1:8090/ --token TOKEN --json OUT.json
//        [--timeout 60] [--chromium /usr/bin/chromium]
//
// Exit code 0 only if every check passes; the texts it read are in OUT.json.

import { chromium } from 'playwright-core';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { BROWSER_GROUP_NICE, lowerBrowserGroups, parseArgs } from './browser.mjs';

const USAGE = 'usage: node web/tests/haptic.mjs --url URL --token TOKEN --json OUT.json [--timeout S] [--chromium PATH]';

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// The box's cells, by id.
const CELLS = ['hp-engaged', 'hp-target', 'hp-handle', 'hp-felt', 'hp-energy', 'hp-dissipated', 'hp-samples'];

async function main() {
  const options = parseArgs(process.argv.slice(2), { timeout: '60', chromium: '/usr/bin/chromium' },
    ['url', 'token', 'json'], USAGE);
  const result = { ok: false, error: null, first: null, later: null, page_errors: [] };
  const deadline = Date.now() + options.timeoutS * 1000;
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'aerotouch-haptic-'));
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: options.chromium,
    headless: true,
    viewport: { width: 1280, height: 800 },
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  result.browser_autogroups = lowerBrowserGroups(userDataDir, BROWSER_GROUP_NICE);
  const page = context.pages()[0] || await context.newPage();
  page.on('pageerror', (err) => result.page_errors.push(err.message));
  const read = () => page.evaluate((ids) => {
    const box = document.getElementById('haptic-panel');
    const cells = {};
    for (const id of ids) cells[id] = (document.getElementById(id) || {}).textContent || null;
    return { shown: Boolean(box) && !box.hidden && box.offsetHeight > 0, cells };
  }, CELLS);
  const waitFor = async (what, check) => {
    for (;;) {
      const r = await read();
      if (check(r)) return r;
      if (Date.now() > deadline) throw new Error(`${what}: not within ${options.timeoutS} s (${JSON.stringify(r)})`);
      await sleep(100);
    }
  };
  try {
    await page.goto(`${options.url}#token=${encodeURIComponent(options.token)}`, { waitUntil: 'load' });
    const number = (text) => Number((text || '').replace(/\s*\(.*$/, '').replace(/[^0-9.+-]/g, ''));
    result.first = (await waitFor('the haptic box shown, engaged, with figures', (r) =>
      r.shown && r.cells['hp-engaged'] === 'yes' && /^\d+\.\d\d N$/.test(r.cells['hp-target'] || '') &&
      /mm$/.test(r.cells['hp-handle'] || '') && /mJ/.test(r.cells['hp-energy'] || ''))).cells;
    // The device loop runs at 1 kHz and the box is pushed at 10 Hz: within 1.5 s of a
    // reading its sample count has grown by more than 500.
    const samples = number(result.first['hp-samples']);
    const readMs = Date.now();
    await sleep(1000);
    result.later = (await waitFor('the sample count growing', (r) => number(r.cells['hp-samples']) > samples + 500)).cells;
    const grewMs = Date.now() - readMs;
    if (grewMs > 1500) throw new Error(`the sample count took ${grewMs} ms to grow by 500`);
    if (result.page_errors.length > 0) throw new Error(`page errors: ${result.page_errors.join('; ')}`);
    result.ok = true;
    console.log(`haptic box: ${JSON.stringify(result.later)}`);
  } catch (err) {
    result.error = err.message;
    console.error(`FAIL: ${err.message}`);
  }
  fs.writeFileSync(options.json, `${JSON.stringify(result, null, 2)}\n`);
  await context.close();
  fs.rmSync(userDataDir, { recursive: true, force: true });
  process.exit(result.ok ? 0 : 1);
}

main().catch((err) => {
  console.error(err);
  process.exit(1);
});
