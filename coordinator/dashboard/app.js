// The single-page app: hash routes (#/page/arg...), one page mounted at a time, live
// progress snapshots from the event stream handed to whichever page is showing.

import { connect } from './events.js';
import { askToken } from './api.js';
import { h, clear, reportError } from './ui.js';
import * as overview from './pages/overview.js';
import * as fleet from './pages/fleet.js';
import * as dataset from './pages/dataset.js';
import * as sweep from './pages/sweep.js';
import * as tables from './pages/tables.js';
import * as flight from './pages/flight.js';

const PAGES = { overview, fleet, dataset, sweep, tables, flight };

let latest = null;
const listeners = new Set();
let current = null;

// What a page gets: the latest snapshot, subscriptions and timers that end with the page.
function makeContext() {
  const cleanups = [];
  const ctx = {
    snapshot: () => latest,
    onSnapshot(fn) {
      listeners.add(fn);
      cleanups.push(() => listeners.delete(fn));
      if (latest) fn(latest);
    },
    // Runs fn now and every ms while the tab is visible; a slow run is never overlapped.
    every(ms, fn) {
      let busy = false;
      let stopped = false;
      const tick = async () => {
        if (busy || stopped || document.visibilityState === 'hidden') return;
        busy = true;
        try { await fn(); } catch (e) { reportError(e); } finally { busy = false; }
      };
      tick();
      const id = setInterval(tick, ms);
      cleanups.push(() => { stopped = true; clearInterval(id); });
    },
    onCleanup(fn) { cleanups.push(fn); },
    go(hash) { location.hash = hash; },
    cleanup() { for (const f of cleanups.splice(0).reverse()) { try { f(); } catch (e) { console.error(e); } } },
  };
  return ctx;
}

async function route() {
  const raw = location.hash.replace(/^#\/?/, '') || 'overview';
  const [name, ...args] = raw.split('/').map(decodeURIComponent);
  const page = PAGES[name] || overview;
  for (const a of document.querySelectorAll('#nav a')) a.classList.toggle('active', a.dataset.page === (PAGES[name] ? name : 'overview'));
  if (current) current.ctx.cleanup();
  const root = clear(document.getElementById('page'));
  const ctx = makeContext();
  current = { ctx, name };
  document.body.dataset.page = PAGES[name] ? name : 'overview';
  try {
    await page.mount(root, args, ctx);
  } catch (e) {
    reportError(e);
    root.append(h('p', { class: 'empty error' }, `This page failed to load: ${e.message}`));
  }
}

// The data directory short of space stops the whole fleet's intake: said on every page.
function showStorage(storage) {
  const banner = document.getElementById('storage-banner');
  banner.hidden = !(storage && storage.short);
  if (banner.hidden) return;
  const refused = storage.results_refused ? ` · ${storage.results_refused} submissions refused so far` : '';
  banner.textContent = `Disk full: ${storage.message}${refused}`;
}

function start() {
  const live = document.getElementById('live');
  connect(
    (snap) => {
      latest = snap;
      showStorage(snap.storage);
      fleet.recordFleet(snap);
      for (const fn of listeners) {
        try { fn(snap); } catch (e) { reportError(e); }
      }
    },
    (state) => {
      live.dataset.state = state;
      live.textContent = state;
    },
  );
  document.getElementById('token-button').addEventListener('click', () => askToken('Set the token for this coordinator.', { force: true }));
  window.addEventListener('hashchange', route);
  route();
}

start();
