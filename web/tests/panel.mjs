// Browser test of the operator panel against a running ground station.
//
//   node web/tests/panel.mjs --url http://127.0.0.1:8090/ --token TOKEN --read-token TOKEN \
//        --screenshot panel.png --json panel.json [--timeout 300] [--chromium /usr/bin/chromium]
//
// Against a fleet (`demo --vehicles 3`): it flies every vehicle from the panel at once
// (align all, approach, a sine profile on all, E-STOP one, a gamepad drives a second
// (the Gamepad API's `navigator.getGamepads` stubbed with a test pad), then E-STOP all), switches the
// vehicle shown with the selector and the overview's rows, checks that a second browser
// with the observers' read-only token sees the same state and cannot command, that
// requests without a token or with a wrong one are refused, and writes the measured rates
// and latencies. Exit code 0 only if every step passes.

import { chromium } from 'playwright-core';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { BROWSER_GROUP_NICE, lowerBrowserGroups, parseArgs } from './browser.mjs';

const USAGE = 'usage: node web/tests/panel.mjs --url URL --token TOKEN --read-token TOKEN ' +
  '--screenshot OUT.png --json OUT.json [--timeout SECONDS] [--chromium PATH]';

const SAMPLE_PERIOD_MS = 100;

function panelArgs(argv) {
  const options = parseArgs(argv, { timeout: '300', chromium: '/usr/bin/chromium' },
    ['url', 'token', 'read-token', 'screenshot', 'json'], USAGE);
  const url = new URL(options.url);
  url.hash = '';
  return { ...options, readToken: options['read-token'], url: url.href };
}

class StepFailed extends Error {}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// Polls `check` until it returns something truthy; fails with `what` after `timeoutMs`.
async function waitFor(what, timeoutMs, check, describe = () => '') {
  const deadline = Date.now() + timeoutMs;
  for (;;) {
    const value = await check();
    if (value) return value;
    if (Date.now() > deadline) {
      const detail = describe();
      throw new StepFailed(`${what}: not within ${(timeoutMs / 1000).toFixed(0)} s${detail ? ` (${detail})` : ''}`);
    }
    await sleep(SAMPLE_PERIOD_MS);
  }
}

function percentiles(values) {
  const finite = values.filter(Number.isFinite).sort((a, b) => a - b);
  const at = (p) => (finite.length === 0 ? null
    : Number(finite[Math.min(finite.length - 1, Math.floor(p * finite.length))].toFixed(2)));
  return { p50: at(0.5), p99: at(0.99), n: finite.length };
}

// What the test reads from a page's debug object (window.aerotouchPanel), in one call.
function readPanel() {
  const panel = window.aerotouchPanel;
  const state = panel.lastState;
  const tel = state && state.telemetry;
  return {
    ms: Date.now(),
    selected: panel.vehicle,
    vehicle: state ? state.vehicle : null,
    fleet: panel.fleet.map((row) => ({
      vehicle: row.vehicle, mode: row.mode, f_d_n: row.f_d_n, safing: row.safing, health: row.link.health,
    })),
    fleetMessages: panel.fleetMessages,
    count: panel.stateMessages,
    features: panel.featureMessages,
    thumbnails: panel.thumbnails,
    plotPoints: panel.plotPoints,
    stamp_s: state ? state.stamp_s : null,
    mode: tel ? tel.control.mode : null,
    f_d_n: tel ? tel.control.f_d_n : null,
    force_n: tel ? tel.control.force_n : null,
    safing: tel ? tel.safing : null,
    f_d_source: tel ? tel.f_d_source : null,
    features_fresh: tel ? tel.control.features_fresh : null,
    unauthorized: state && state.ground ? state.ground.unauthorized : null,
  };
}

// Reads the first page every SAMPLE_PERIOD_MS in the background; steps look at the samples.
class Sampler {
  constructor(page) {
    this.page = page;
    this.samples = [];
    this.running = false;
    this.error = null;
  }

  start() {
    this.running = true;
    this.done = (async () => {
      while (this.running) {
        try {
          this.samples.push(await this.page.evaluate(readPanel));
        } catch (err) {
          this.error = err;
          this.running = false;
          return;
        }
        await sleep(SAMPLE_PERIOD_MS);
      }
    })();
  }

  async stop() {
    this.running = false;
    await this.done;
  }

  latest() {
    if (this.error) throw new StepFailed(`reading the page failed: ${this.error.message}`);
    return this.samples[this.samples.length - 1] || null;
  }

  since(ms) {
    return this.samples.filter((s) => s.ms >= ms);
  }

  // How long, up to the latest sample, `predicate` has held without a break (ms).
  heldFor(predicate) {
    let i = this.samples.length - 1;
    if (i < 0 || !predicate(this.samples[i])) return 0;
    while (i > 0 && predicate(this.samples[i - 1])) i -= 1;
    return this.latest().ms - this.samples[i].ms;
  }
}

// Clicks a command button and returns the HTTP status of the POST it makes.
async function clickCommand(page, selector, apiPath) {
  const [response] = await Promise.all([
    page.waitForResponse((r) => r.request().method() === 'POST' && new URL(r.url()).pathname === apiPath,
      { timeout: 5000 }),
    page.click(selector),
  ]);
  return response.status();
}

async function expectOk(page, selector, apiPath) {
  const status = await clickCommand(page, selector, apiPath);
  if (status !== 200) {
    const line = await page.textContent('#status-line');
    throw new StepFailed(`${selector} → POST ${apiPath} answered ${status}: ${line.trim()}`);
  }
}

// The panel's newest events, for failure messages.
async function recentEvents(page, n = 5) {
  const items = await page.$$eval('#events li', (lis) => lis.map((li) => li.textContent));
  return items.slice(0, n).join(' | ');
}

// A vehicle's API path.
const vpath = (vehicle, rest) => `/api/vehicles/${encodeURIComponent(vehicle)}${rest}`;

// A vehicle's row in a sample's fleet overview.
const row = (sample, vehicle) => (sample && sample.fleet ? sample.fleet.find((r) => r.vehicle === vehicle) : null) || {};

async function main() {
  const options = panelArgs(process.argv.slice(2));
  const result = {
    ok: false, failed_step: null, error: null,
    state_rate_hz: null, state_rate_window_s: null, state_rate_10s_min_hz: null,
    receive_latency_ms: null, draw_latency_ms: null, thumbnails: 0, vehicles: [],
    steps: {}, page_errors: [], console_errors: [], csp_violations: [],
  };
  let currentStep = 'launch';

  const overall = setTimeout(() => {
    console.error(`FAIL: overall timeout of ${options.timeoutS} s during step "${currentStep}"`);
    result.failed_step = currentStep;
    result.error = 'overall timeout';
    fs.writeFileSync(options.json, `${JSON.stringify(result, null, 2)}\n`);
    process.exit(1);
  }, options.timeoutS * 1000);

  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'aerotouch-panel-'));
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: options.chromium,
    headless: true,
    viewport: { width: 1280, height: 800 },
    // `--user-data-dir` is given as the first argument: Playwright refuses it in `args`.
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  const browser = context.browser();
  result.browser_autogroups = lowerBrowserGroups(userDataDir, BROWSER_GROUP_NICE);

  function watchErrors(page, label) {
    page.on('pageerror', (err) => result.page_errors.push(`${label}: ${err.message}`));
    page.on('console', (msg) => {
      // Chromium logs every non-2xx answer as an error; those are expected here (401).
      if (msg.type() === 'error' && result.console_errors.length < 50) {
        result.console_errors.push(`${label}: ${msg.text()}`);
      }
    });
  }

  // Whatever the panel's Content-Security-Policy blocks, on every page of the run.
  await context.addInitScript(() => {
    window.aerotouchCspViolations = [];
    document.addEventListener('securitypolicyviolation', (e) => {
      window.aerotouchCspViolations.push(`${e.violatedDirective} blocked ${e.blockedURI || 'inline'}`);
    });
  });
  // No gamepad here: the first browser's `navigator.getGamepads` returns the pads the
  // steps set (the Gamepad API's objects, in the standard layout).
  await context.addInitScript(() => {
    window.aerotouchTestPads = [];
    Object.defineProperty(Navigator.prototype, 'getGamepads', {
      value: () => window.aerotouchTestPads,
      configurable: true,
    });
  });
  const page = context.pages()[0] || await context.newPage();
  watchErrors(page, 'page 1');
  // The test pad: `buttons` index → value (0…1), or null for no pad.
  const setPad = (buttons) => page.evaluate((b) => {
    window.aerotouchTestPads = b === null ? [] : [{
      id: 'aerotouch test pad (STANDARD GAMEPAD)', index: 0, connected: true, mapping: 'standard',
      timestamp: performance.now(), axes: [0, 0, 0, 0],
      buttons: Array.from({ length: 17 }, (_, i) => ({ pressed: (b[i] || 0) > 0.5, touched: (b[i] || 0) > 0, value: b[i] || 0 })),
    }];
  }, buttons);
  const RB = 5;
  const RT = 7;
  const B = 1;
  const sampler = new Sampler(page);

  async function step(name, title, body) {
    currentStep = name;
    const started = Date.now();
    process.stdout.write(`${name}. ${title} … `);
    try {
      await body();
      if (result.page_errors.length > 0) {
        throw new StepFailed(`uncaught page error: ${result.page_errors.join('; ')}`);
      }
      const blocked = await page.evaluate(() => window.aerotouchCspViolations || []).catch(() => []);
      if (blocked.length > 0) {
        result.csp_violations = blocked;
        throw new StepFailed(`the Content-Security-Policy blocked: ${blocked.join('; ')}`);
      }
    } catch (err) {
      result.steps[name] = { ok: false, duration_s: (Date.now() - started) / 1000 };
      console.log('FAILED');
      throw Object.assign(err, { step: name });
    }
    const duration = (Date.now() - started) / 1000;
    result.steps[name] = { ok: true, duration_s: duration };
    console.log(`ok (${duration.toFixed(1)} s)`);
  }

  const mode = () => (sampler.latest() || {}).mode;
  // The fleet's names (step a) and the one the steps fly through the plots: the first.
  let vehicles = [];
  let v1 = null;
  const fleetModes = () => vehicles.map((v) => `${v} ${row(sampler.latest(), v).mode}`).join(', ');
  let bStartMs = null;
  let steadyEndMs = null;
  let profileStartMs = null;

  try {
    await step('a', 'the panel loads and its WebSocket connects', async () => {
      const answer = await page.goto(`${options.url}#token=${encodeURIComponent(options.token)}`, { waitUntil: 'load' });
      const policy = answer.headers()['content-security-policy'] || '';
      if (!policy.includes("default-src 'self'")) {
        throw new StepFailed(`the page came without its Content-Security-Policy (${JSON.stringify(policy)})`);
      }
      await page.waitForSelector('#ws-status[data-state="connected"]', { timeout: 10000 })
        .catch(() => { throw new StepFailed('#ws-status did not show "connected" within 10 s'); });
      if (new URL(page.url()).hash.includes('token')) {
        throw new StepFailed('the token is still in the address bar');
      }
      sampler.start();
      // The fleet: a selector and an overview row per vehicle.
      await waitFor('the fleet overview', 5000, async () => (await page.$$('#fleet-table tbody tr')).length >= 2,
        () => 'fewer than two rows: run the demo with --vehicles 3');
      vehicles = await page.$$eval('#vehicle-select option', (options) => options.map((o) => o.value));
      const rows = await page.$$eval('#fleet-table tbody tr', (trs) => trs.map((tr) => tr.dataset.vehicle));
      if (vehicles.length < 2 || rows.join() !== vehicles.join() || !(await page.isVisible('#vehicle-select'))) {
        throw new StepFailed(`selector ${JSON.stringify(vehicles)}, overview rows ${JSON.stringify(rows)}`);
      }
      result.vehicles = vehicles;
      [v1] = vehicles;
      const shown = (await page.textContent('#vehicle')).trim();
      if (shown !== v1) throw new StepFailed(`#vehicle shows "${shown}", not the first vehicle ${v1}`);
    });

    await step('b', 'telemetry arrives and is plotted', async () => {
      bStartMs = Date.now();
      await waitFor('a first state message', 5000, () => sampler.latest());
      // The plots move: new state messages keep coming and land in the plot (a functional
      // check; the rate is a figure in the JSON, not asserted).
      const first = sampler.latest();
      await waitFor('20 more state messages, plotted', 10000, () => {
        const last = sampler.latest();
        return last.count - first.count >= 20 && last.plotPoints > 0;
      }, () => `${sampler.latest().count - first.count} messages, ${sampler.latest().plotPoints} plot points`);
    });

    await step('params', 'the parameter table follows the agent\'s specs; a safety limit cannot be raised', async () => {
      await waitFor('the vehicle in hover', 30000, () => mode() === 'hover', () => `mode ${mode()}`);
      const info = () => page.textContent('#params-info');
      const counts = /^(\d+) parameters, (\d+) settable, (\d+) safety limits$/;
      let reloadedMs = Date.now();
      await waitFor('the agent\'s parameters in the table', 20000, async () => {
        if (counts.test((await info()).trim())) return true;
        if (Date.now() - reloadedMs > 3000) {
          await page.click('#params-reload');
          reloadedMs = Date.now();
        }
        return false;
      }, () => 'no table yet');
      const [, total, live, safety] = (await info()).trim().match(counts).map(Number);
      result.params = { total, live, safety };
      if (!(live > 0 && live < total && safety > 0 && safety < live)) {
        throw new StepFailed(`counts do not look like the agent's specs: ${(await info()).trim()}`);
      }
      const row = (name) => `#params-table tr[data-name="${name}"]`;
      const limit = row('controller.modes.force_limit_n');
      if ((await page.textContent(`${limit} td.unit`)).trim() !== 'N') {
        throw new StepFailed('force_limit_n has no unit N');
      }
      if (await page.$(`${row('agent.control_hz')} input`)) {
        throw new StepFailed('agent.control_hz (fixed at start-up) has an input');
      }
      const before = await page.inputValue(`${limit} input`);
      await page.fill(`${limit} input`, '30');
      const status = await clickCommand(page, '#params-apply', vpath(v1, '/params'));
      await page.waitForSelector(`${limit}.refused`, { timeout: 3000 })
        .catch(() => { throw new StepFailed(`force limit 30 N: answered ${status}, row not marked refused`); });
      const why = (await page.textContent(`${limit} td.why`)).trim();
      if (status !== 400 || !why.includes('safety limit')) {
        throw new StepFailed(`force limit 30 N: answered ${status}, "${why}"`);
      }
      await page.click('#params-reload');
      await waitFor('the table reloaded with the limit unchanged', 5000, async () =>
        (await page.inputValue(`${limit} input`)) === before);
    });

    await step('c', 'align all and approach from the panel until every vehicle tracks', async () => {
      const describe = () => {
        const s = sampler.latest();
        return `mode ${s.mode}, features_fresh ${s.features_fresh}`;
      };
      // The agent checks each mode command and may refuse it after the station has sent it
      // on (align without fresh features): ask again while the mode has not moved.
      let askedMs = -Infinity;
      const allIn = (modes) => vehicles.every((v) => modes.includes(row(sampler.latest(), v).mode));
      await waitFor('every vehicle in hover to start from', 30000, () => allIn(['hover']), fleetModes);
      const alignBy = Date.now() + 60000;
      while (vehicles.some((v) => row(sampler.latest(), v).mode === 'hover')) {
        if (Date.now() > alignBy) throw new StepFailed(`mode align: not within 60 s (${fleetModes()}; ${describe()})`);
        if (Date.now() - askedMs >= 8000) {
          await expectOk(page, '#fleet-align', '/api/fleet/mode');
          askedMs = Date.now();
        }
        await sleep(SAMPLE_PERIOD_MS);
      }
      // Once aligned for its dwell time the agent goes on to approach by itself (its
      // auto-advance); if it stays in align 4 s with features fresh for 3 s, ask for it.
      const aligned = () => sampler.heldFor((s) => s.mode === 'align') >= 4000 &&
        sampler.heldFor((s) => s.features_fresh === true) >= 3000;
      const trackBy = Date.now() + 60000;
      askedMs = -Infinity;
      result.approach = 'by the agent';
      // The others are watched in the overview: one in align for 8 s gets "approach all"
      // (a vehicle past approach refuses it, which does no harm).
      const alignedSince = new Map();
      while (!allIn(['track'])) {
        if (Date.now() > trackBy) throw new StepFailed(`mode track (contact): not within 60 s (${fleetModes()}; ${describe()})`);
        const back = vehicles.find((v) => ['hover', 'retreat'].includes(row(sampler.latest(), v).mode));
        if (back) {
          throw new StepFailed(`${back} went back to ${row(sampler.latest(), back).mode} before contact (events: ${await recentEvents(page)})`);
        }
        if (mode() === 'align' && aligned() && Date.now() - askedMs >= 5000) {
          await expectOk(page, '#btn-approach', vpath(v1, '/mode'));
          askedMs = Date.now();
          result.approach = 'clicked';
        }
        for (const v of vehicles) {
          if (row(sampler.latest(), v).mode !== 'align') alignedSince.delete(v);
          else if (!alignedSince.has(v)) alignedSince.set(v, Date.now());
        }
        const stuck = [...alignedSince.values()].some((t) => Date.now() - t >= 8000);
        if (stuck && Date.now() - askedMs >= 5000) {
          await expectOk(page, '#fleet-approach', '/api/fleet/mode');
          askedMs = Date.now();
          alignedSince.clear();
          result.approach = 'clicked (all)';
        }
        await sleep(SAMPLE_PERIOD_MS);
      }
      // This station commands: the header says so, and offers no takeover.
      let holder = '';
      await waitFor('#lease-holder showing "this station"', 3000,
        async () => (holder = (await page.textContent('#lease-holder')).trim()) === 'this station',
        () => `#lease-holder "${holder}"`);
      if (await page.isVisible('#btn-take-over')) {
        throw new StepFailed('"take over" offered while this station commands');
      }
    });

    await step('d', 'a sine profile started on all from the form moves every f_d', async () => {
      await page.selectOption('#profile-kind', 'sine');
      await page.fill('#profile-sine-mean_n', '2');
      await page.fill('#profile-sine-amplitude_n', '1');
      await page.fill('#profile-sine-period_s', '10'); // the paper's f_sine
      // Long enough to outlast the steps up to the E-STOPs: a profile's end is a trip.
      await page.fill('#profile-sine-duration_s', '60');
      profileStartMs = Date.now();
      await expectOk(page, '#fleet-profile-start', '/api/fleet/profile/start');
      let span = 0;
      await waitFor('f_d spanning ≥ 0.8 N with f_d_source stream', 8000, () => {
        const after = sampler.since(profileStartMs)
          .filter((s) => s.stamp_s * 1000 >= profileStartMs && Number.isFinite(s.f_d_n));
        if (after.length === 0) return false;
        const values = after.map((s) => s.f_d_n);
        span = Math.max(...values) - Math.min(...values);
        return span >= 0.8 && sampler.latest().f_d_source === 'stream';
      }, () => `span ${span.toFixed(2)} N, f_d_source ${sampler.latest().f_d_source}, mode ${mode()}`);
      // Every vehicle's f_d moves, as the overview shows it.
      const spans = {};
      // From 1 s after the start: the step from the value before to the profile's is not it.
      await waitFor('every vehicle\'s f_d spanning ≥ 0.8 N in the overview', 10000, () => vehicles.every((v) => {
        const values = sampler.since(profileStartMs + 1000).map((s) => row(s, v).f_d_n).filter(Number.isFinite);
        spans[v] = values.length === 0 ? 0 : Math.max(...values) - Math.min(...values);
        return spans[v] >= 0.8;
      }), () => JSON.stringify(spans));
      // The overview's link health: each vehicle's telemetry seen fresh, none lost.
      for (const v of vehicles) {
        const health = sampler.since(profileStartMs).map((s) => row(s, v).health);
        if (!health.includes('ok') || health.includes('lost')) {
          throw new StepFailed(`${v}'s link health in the overview: ${[...new Set(health)].join(', ')}`);
        }
      }
    });

    await step('selector', 'the selector and the overview\'s rows switch the vehicle shown', async () => {
      const v2 = vehicles[1];
      const showing = async (v) => {
        const before = sampler.latest().count;
        await waitFor(`${v}'s telemetry shown`, 5000, async () => {
          const s = sampler.latest();
          return s.selected === v && s.vehicle === v && s.count - before >= 10 && s.plotPoints > 0 &&
            (await page.textContent('#vehicle')).trim() === v &&
            (await page.getAttribute('#fleet-table tr.selected', 'data-vehicle')) === v;
        }, () => `selected ${sampler.latest().selected}, state of ${sampler.latest().vehicle}`);
        if (mode() !== 'track') throw new StepFailed(`${v} shows mode ${mode()}, not track`);
      };
      await page.selectOption('#vehicle-select', v2);
      const thumbnailsBefore = sampler.latest().thumbnails;
      await showing(v2);
      // Its camera too (the panel subscribes to the frames of the vehicle it shows).
      await waitFor(`${v2}'s camera thumbnails`, 5000, () => sampler.latest().thumbnails > thumbnailsBefore);
      await page.click(`#fleet-table tr[data-vehicle="${v1}"]`);
      await showing(v1);
    });

    await step('two-browsers', 'an observer\'s browser (read-only token) sees the same and cannot command', async () => {
      const other = await browser.newContext({ viewport: { width: 1280, height: 800 } });
      try {
        const page2 = await other.newPage();
        watchErrors(page2, 'page 2');
        await page2.goto(`${options.url}#token=${encodeURIComponent(options.readToken)}`, { waitUntil: 'load' });
        await page2.waitForSelector('#ws-status[data-state="connected"]', { timeout: 10000 })
          .catch(() => { throw new StepFailed('page 2: #ws-status did not show "connected" within 10 s'); });
        const both = async (selector) => Promise.all([page.textContent(selector), page2.textContent(selector)]);
        let seen = null;
        await waitFor('page 2 showing the same #mode and #events as page 1', 10000, async () => {
          const [mode1, mode2] = await both('#mode');
          const [events1, events2] = await both('#events');
          seen = { mode1, mode2, same_events: events1 === events2 };
          return mode1 === mode2 && events1 === events2 && events1 !== '';
        }, () => JSON.stringify(seen));
        const observer = await page2.evaluate(() => window.aerotouchPanel.access);
        if (observer !== 'read') throw new StepFailed(`page 2's access is ${observer}, not read`);
        for (const button of ['#btn-hold', '#estop', '#fleet-estop', '#profile-start', '#fd-slider']) {
          if (!(await page2.isDisabled(button))) throw new StepFailed(`page 2 (read-only) has ${button} enabled`);
        }

        const modeBefore = mode();
        if (modeBefore !== 'track') {
          throw new StepFailed(`the vehicle left track before this check (mode ${modeBefore}; events: ${await recentEvents(page)})`);
        }
        const unauthorizedBefore = sampler.latest().unauthorized;
        // The buttons are off; a command sent anyway with the read-only token is refused.
        const status = await page2.evaluate(async ([path, readToken]) => (await fetch(path, {
          method: 'POST',
          headers: { 'Content-Type': 'application/json', Authorization: `Bearer ${readToken}` },
          body: JSON.stringify({ command: 'hold' }),
        })).status, [vpath(v1, '/mode'), options.readToken]);
        if (status !== 403) throw new StepFailed(`page 2: hold with the read-only token answered ${status}, not 403`);
        const clickedMs = Date.now();
        await sleep(2000);
        const changed = sampler.since(clickedMs).find((s) => s.mode !== modeBefore);
        if (changed) {
          throw new StepFailed(`the mode changed to ${changed.mode} after a refused hold (events: ${await recentEvents(page)})`);
        }
        const unauthorizedAfter = sampler.latest().unauthorized;
        if (unauthorizedBefore !== null && !(unauthorizedAfter > unauthorizedBefore)) {
          throw new StepFailed(`ground.unauthorized did not count the refusal (${unauthorizedBefore} → ${unauthorizedAfter})`);
        }
      } finally {
        await other.close();
      }
    });

    await step('e', 'screenshot while tracking the profile', async () => {
      await sleep(Math.max(0, profileStartMs + 5000 - Date.now()));
      await page.screenshot({ path: options.screenshot, fullPage: true });
      steadyEndMs = Date.now();
      if (mode() !== 'track') throw new StepFailed(`mode ${mode()} at the screenshot, not track`);
    });

    await step('f', 'E-STOP ramps the selected vehicle\'s force down and leaves track; the others fly on', async () => {
      const before = sampler.latest();
      if (before.mode !== 'track') {
        throw new StepFailed(`the vehicle left track before the E-STOP (mode ${before.mode}; events: ${await recentEvents(page)})`);
      }
      const clickedMs = Date.now();
      await expectOk(page, '#estop', vpath(v1, '/estop'));
      const describe = () => {
        const s = sampler.latest();
        return `mode ${s.mode}, safing ${s.safing}, f_d_source ${s.f_d_source}, f_d ${s.f_d_n?.toFixed(2)} N`;
      };
      await waitFor('safing stopped (or f_d_source ramp_down/latched)', 10000 - (Date.now() - clickedMs), () => {
        const s = sampler.latest();
        return s.safing === 'stopped' || s.f_d_source === 'ramp_down' || s.f_d_source === 'latched';
      }, describe);
      await waitFor('f_d ≤ 0.5 N', 15000 - (Date.now() - clickedMs), () => sampler.latest().f_d_n <= 0.5, describe);
      const peak = Math.max(...sampler.since(clickedMs).map((s) => s.f_d_n).filter(Number.isFinite));
      result.estop = { f_d_at_click_n: before.f_d_n, f_d_peak_after_n: peak };
      await waitFor('mode leaving track', 30000 - (Date.now() - clickedMs), () => mode() !== 'track', describe);
      result.estop.mode_after = mode();
      const others = vehicles.slice(1).filter((v) => row(sampler.latest(), v).mode !== 'track');
      if (others.length > 0) throw new StepFailed(`E-STOP of ${v1} took others out of track too: ${fleetModes()}`);
    });

    await step('gamepad', 'a gamepad drives f_d (RB held, RT); letting go of RB retreats; B is E-STOP', async () => {
      const v2 = vehicles[1];
      await page.selectOption('#vehicle-select', v2);
      await waitFor(`${v2} shown`, 5000, () => {
        const s = sampler.latest();
        return s.selected === v2 && s.vehicle === v2;
      });
      if (mode() !== 'track') throw new StepFailed(`${v2} shows mode ${mode()}, not track`);
      // A hold past its range is refused, and nothing streams from it.
      const badHold = await page.evaluate(async ({ path, token }) => (await fetch(path, {
        method: 'POST',
        headers: { 'Content-Type': 'application/json', Authorization: `Bearer ${token}` },
        body: JSON.stringify({ f_d_n: 1, hold_s: 5 }),
      })).status, { path: vpath(v2, '/force'), token: options.token });
      if (badHold !== 400) throw new StepFailed(`a hold of 5 s answered ${badHold}, not 400`);
      await setPad({});
      await waitFor('the pad shown', 2000, async () => (await page.textContent('#pad-status')).includes('aerotouch test pad'));
      await page.check('#pad-drive');
      const g = (await page.evaluate(() => window.aerotouchPanel.limits)).gamepad;
      if (!g) throw new StepFailed('the panel has no gamepad mapping from the ground');
      // Where the dead band shows: without it the panel would ask 0.21 N more.
      const trigger = 0.3;
      const expected = g.min_f_d_n + (g.max_f_d_n - g.min_f_d_n) * (trigger - g.dead_band) / (1 - g.dead_band);
      const pulledMs = Date.now();
      await setPad({ [RB]: 1, [RT]: trigger });
      const near = (s) => s.vehicle === v2 && Math.abs(s.f_d_n - expected) < 0.05;
      let padText = '';
      const describe = () => `f_d ${sampler.latest().f_d_n?.toFixed(2)} N (source ${sampler.latest().f_d_source}), ` +
        `expected ${expected.toFixed(2)} N; the pad: ${padText}`;
      await waitFor(`${v2}'s f_d at ${expected.toFixed(2)} N for 1 s`, 15000, async () => {
        padText = (await page.textContent('#pad-status')).trim();
        return sampler.heldFor(near) >= 1000;
      }, describe);
      result.gamepad = {
        expected_f_d_n: Number(expected.toFixed(3)),
        reached_s: Number(((Date.now() - pulledMs) / 1000).toFixed(1)),
        f_d_source: sampler.latest().f_d_source,
      };
      if (sampler.latest().mode !== 'track') throw new StepFailed(`${v2} left track while the pad drove it`);
      // The pad's targets stop reaching the ground (RB still held: a tab whose requests
      // stall): the ground holds the last only 0.5 s, the stream stops, the agent trips.
      const forcePath = vpath(v2, '/force');
      const stall = (route) => route.abort();
      await page.route((url) => url.pathname === forcePath, stall);
      const stalledMs = Date.now();
      await waitFor(`${v2} tripping on the lost stream`, 5000, () => sampler.latest().safing === 'stream_lost',
        () => `safing ${sampler.latest().safing}, f_d_source ${sampler.latest().f_d_source}`);
      result.gamepad.stream_lost_after_s = Number(((Date.now() - stalledMs) / 1000).toFixed(2));
      await page.unroute((url) => url.pathname === forcePath, stall);
      // Letting go of RB: a retreat for the vehicle it drove.
      const [retreat] = await Promise.all([
        page.waitForRequest((r) => r.method() === 'POST' && new URL(r.url()).pathname === vpath(v2, '/mode'), { timeout: 3000 }),
        setPad({ [RT]: trigger }),
      ]);
      if (JSON.parse(retreat.postData() || '{}').command !== 'retreat') {
        throw new StepFailed(`letting go of RB sent ${retreat.postData()}, not a retreat`);
      }
      await waitFor(`${v2} leaving track`, 30000, () => mode() !== 'track', () => `mode ${mode()}`);
      result.gamepad.mode_after_release = mode();
      // B: E-STOP, once per press.
      const [estop] = await Promise.all([
        page.waitForResponse((r) => r.request().method() === 'POST' && new URL(r.url()).pathname === vpath(v2, '/estop'), { timeout: 3000 }),
        setPad({ [B]: 1 }),
      ]);
      if (estop.status() !== 200) throw new StepFailed(`B → E-STOP answered ${estop.status()}`);
      if (await page.isChecked('#pad-drive')) throw new StepFailed('the pad still drives after its E-STOP');
      await setPad(null);
      await page.click(`#fleet-table tr[data-vehicle="${v1}"]`);
      await waitFor(`${v1} shown again`, 5000, () => sampler.latest().vehicle === v1);
    });

    await step('estop-all', 'E-STOP ALL takes every vehicle out of track', async () => {
      // The ones still tracking (the gamepad's vehicle retreated).
      const stillTracking = vehicles.slice(1).filter((v) => row(sampler.latest(), v).mode === 'track');
      if (stillTracking.length === 0) throw new StepFailed(`no vehicle is still tracking: ${fleetModes()}`);
      const clickedMs = Date.now();
      await expectOk(page, '#fleet-estop', '/api/fleet/estop');
      // Its own doing: the agents report the stop (not the profile's end, long after).
      const safing = () => stillTracking.map((v) => `${v} ${row(sampler.latest(), v).safing}`).join(', ');
      await waitFor('the others reporting safing stopped', 10000, () =>
        stillTracking.every((v) => row(sampler.latest(), v).safing === 'stopped'), safing);
      await waitFor('every vehicle out of track', 30000, () =>
        vehicles.every((v) => !['track', 'approach'].includes(row(sampler.latest(), v).mode)), fleetModes);
      result.estop_all_s = Number(((Date.now() - clickedMs) / 1000).toFixed(1));
    });

    await step('g', 'commands without the token or with a wrong one are refused', async () => {
      const statuses = await page.evaluate(async (path) => {
        const post = (headers) => fetch(path, {
          method: 'POST',
          headers: { 'Content-Type': 'application/json', ...headers },
          body: JSON.stringify({ command: 'align' }),
        }).then((r) => r.status);
        return {
          none: await post({}),
          wrong: await post({ Authorization: 'Bearer not-the-token' }),
          read: await fetch('/api/vehicles').then((r) => r.status),
        };
      }, vpath(v1, '/mode'));
      if (statuses.none !== 401) throw new StepFailed(`no token: answered ${statuses.none}, not 401`);
      if (statuses.wrong !== 401) throw new StepFailed(`a wrong token: answered ${statuses.wrong}, not 401`);
      if (statuses.read !== 401) throw new StepFailed(`a read without a token: answered ${statuses.read}, not 401`);
      const sentMs = Date.now();
      await sleep(2000);
      const aligned = sampler.since(sentMs).find((s) => s.mode === 'align');
      if (aligned) throw new StepFailed('the mode went to align after refused commands');
    });

    await step('h', 'figures', async () => {
      const figures = await page.evaluate(() => ({
        latencies: window.aerotouchPanel.latencies,
        drawLatencies: window.aerotouchPanel.drawLatencies,
        thumbnails: window.aerotouchPanel.thumbnails,
      }));
      // The state rate over one window from b to the screenshot (e, still tracking: at
      // least 10 s), and the slowest 10 s within it to show it was steady.
      const steady = sampler.samples.filter((s) => s.ms >= bStartMs && s.ms <= steadyEndMs);
      if (steady.length >= 2) {
        const first = steady[0];
        const last = steady[steady.length - 1];
        result.state_rate_window_s = Number(((last.ms - first.ms) / 1000).toFixed(1));
        result.state_rate_hz = Number(((last.count - first.count) * 1000 / (last.ms - first.ms)).toFixed(1));
        let slowest = null;
        let j = 0;
        for (let i = 0; i < steady.length; i += 1) {
          while (j < steady.length && steady[j].ms - steady[i].ms < 10000) j += 1;
          if (j === steady.length) break;
          const hz = (steady[j].count - steady[i].count) * 1000 / (steady[j].ms - steady[i].ms);
          slowest = slowest === null ? hz : Math.min(slowest, hz);
        }
        result.state_rate_10s_min_hz = slowest === null ? null : Number(slowest.toFixed(1));
      }
      result.receive_latency_ms = percentiles(figures.latencies);
      result.draw_latency_ms = percentiles(figures.drawLatencies);
      result.thumbnails = figures.thumbnails;
    });
    result.ok = true;
  } catch (err) {
    result.failed_step = err.step || currentStep;
    // Playwright's messages repeat the address, token included: keep it out of the logs.
    result.error = err.message.split(options.token).join('<token>').split(options.readToken).join('<read token>');
    console.error(`FAIL in step ${result.failed_step}: ${result.error}`);
  } finally {
    await sampler.stop();
    fs.writeFileSync(options.json, `${JSON.stringify(result, null, 2)}\n`);
    await context.close().catch(() => {});
    fs.rmSync(userDataDir, { recursive: true, force: true });
    clearTimeout(overall);
  }

  const r = result;
  if (r.state_rate_hz !== null) {
    console.log(`state rate ${r.state_rate_hz} Hz over ${r.state_rate_window_s} s (slowest 10 s: ${r.state_rate_10s_min_hz} Hz)`);
  }
  if (r.receive_latency_ms) {
    console.log(`receive latency p50 ${r.receive_latency_ms.p50} ms, p99 ${r.receive_latency_ms.p99} ms (n ${r.receive_latency_ms.n})`);
    console.log(`draw latency p50 ${r.draw_latency_ms.p50} ms, p99 ${r.draw_latency_ms.p99} ms (n ${r.draw_latency_ms.n})`);
  }
  console.log(`browser scheduling groups: ${r.browser_autogroups}`);
  console.log(`thumbnails ${r.thumbnails}; console errors ${r.console_errors.length}; ${r.ok ? 'PASS' : `FAIL (step ${r.failed_step})`}`);
  return r.ok ? 0 : 1;
}

main().then((code) => process.exit(code), (err) => {
  console.error(`FAIL: ${err.message}`);
  process.exit(1);
});
