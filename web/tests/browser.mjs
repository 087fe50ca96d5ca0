// What the browser tests share: Chromium's scheduling on a machine it shares with the
// real-time simulator.

import fs from 'node:fs';

// Playwright starts Chromium in a session of its own. With the kernel's autogroup
// scheduling (/proc/sys/kernel/sched_autogroup_enabled) a session is one scheduling group
// with the same CPU share as the test's whole session (the real-time simulator, the agent,
// the ground), whatever the processes' nice values: a page opening could starve the
// simulator. The browser's group is niced instead (lowering a priority needs no privilege).
export const BROWSER_GROUP_NICE = 10;

/// Sets the autogroup nice of every group holding a process whose command line names
/// `marker` (the browser's user-data directory); returns what it did, for the figures.
export function lowerBrowserGroups(marker, nice) {
  const done = new Map();
  let pids = [];
  try {
    pids = fs.readdirSync('/proc').filter((d) => /^\d+$/.test(d));
  } catch {
    return 'no /proc';
  }
  for (const pid of pids) {
    try {
      if (!fs.readFileSync(`/proc/${pid}/cmdline`, 'latin1').includes(marker)) continue;
      const group = fs.readFileSync(`/proc/${pid}/autogroup`, 'latin1').split(' ')[0];
      if (done.has(group)) continue;
      fs.writeFileSync(`/proc/${pid}/autogroup`, `${nice}`);
      done.set(group, fs.readFileSync(`/proc/${pid}/autogroup`, 'latin1').trim());
    } catch {
      // Gone, not ours, or no autogroup support: nothing to lower.
    }
  }
  return done.size > 0 ? [...done.values()].join(', ') : 'none (no autogroup scheduling)';
}

// `--key value` pairs over `defaults`; each of `required` must be given, `--timeout` a
// positive number of seconds (as `timeoutS`). A malformed line throws `usage`.
export function parseArgs(argv, defaults, required, usage) {
  const options = { ...defaults };
  for (let i = 0; i < argv.length; i += 2) {
    const key = argv[i];
    const value = argv[i + 1];
    if (!key.startsWith('--') || value === undefined) throw new Error(usage);
    options[key.slice(2)] = value;
  }
  for (const name of required) {
    if (!options[name]) throw new Error(`--${name} is missing\n${usage}`);
  }
  const timeoutS = Number(options.timeout);
  if (!Number.isFinite(timeoutS) || timeoutS <= 0) throw new Error(`--timeout ${options.timeout}: not a positive number`);
  return { ...options, timeoutS };
}
