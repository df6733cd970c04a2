// Fleet: solver workers and trainers, their heartbeats (stale ones flagged) and throughput.

import { get, getOptional } from '../api.js';
import { h, panel, sig, num, KeyedTable, badge } from '../ui.js';
import { LineChart } from '../charts.js';

// Workers poll about every second; a silent one is lost after the coordinator's worker
// timeout (10 s by default). Flag well before that.
export const STALE_S = 5;

const heartbeat = (s) => `${sig(s, 2)} s${s > STALE_S ? ' ⚠' : ''}`;
const staleClass = (r) => (r.state === 'alive' && r.seconds_since_last_poll > STALE_S ? 'stale' : r.state === 'alive' ? '' : 'lost');

// Fleet throughput since the dashboard opened, recorded from every live snapshot whichever
// page is showing (app.js calls recordFleet), so the chart has a history when opened.
const history = [[], [], []];
export function recordFleet(snap) {
  const rate = snap.datasets.reduce((a, d) => a + (d.state === 'running' ? d.trajectories_per_second : 0), 0);
  history[0].push(snap.at_ms / 1000);
  history[1].push(rate);
  history[2].push(snap.workers.alive);
  if (history[0].length > 3600) history.forEach((c) => c.shift());
}

export async function mount(root, _args, ctx) {
  const workers = new KeyedTable([
    { key: 'id', label: 'id', num: true, value: (w) => w.id },
    { key: 'host', label: 'host', value: (w) => w.host },
    { key: 'state', label: 'state', value: (w) => (w.state === 'alive' && w.seconds_since_last_poll > STALE_S ? 'stale' : w.state) },
    { key: 'threads', label: 'threads', num: true, value: (w) => w.threads },
    { key: 'heartbeat', label: 'since last heartbeat', num: true, value: (w) => heartbeat(w.seconds_since_last_poll), sort: (w) => w.seconds_since_last_poll },
    { key: 'done', label: 'trajectories done', num: true, value: (w) => num(w.trajectories_done), sort: (w) => w.trajectories_done },
    { key: 'rate', label: 'traj/s (1 min)', num: true, value: (w) => sig(w.trajectories_per_second, 3), sort: (w) => w.trajectories_per_second },
    // Results refused by validation: a worker that keeps sending them is broken or hostile.
    { key: 'bad', label: 'bad results', num: true, value: (w) => num(w.bad_results ?? 0), sort: (w) => w.bad_results ?? 0 },
  ], { rowClass: staleClass, sortable: true, emptyText: 'No worker has registered. Start one with: worker --coordinator http://HOST:50051' });

  const trainers = new KeyedTable([
    { key: 'id', label: 'id', num: true, value: (t) => t.id },
    { key: 'host', label: 'host', value: (t) => t.host },
    { key: 'backend', label: 'backend', value: (t) => t.backend },
    { key: 'state', label: 'state', value: (t) => (t.state === 'alive' && t.seconds_since_last_poll > STALE_S ? 'stale' : t.state) },
    { key: 'heartbeat', label: 'since last heartbeat', num: true, value: (t) => heartbeat(t.seconds_since_last_poll), sort: (t) => t.seconds_since_last_poll },
    { key: 'cell', label: 'training', value: (t) => (t.cell === null || t.cell === undefined ? 'idle' : typeof t.cell === 'object' ? JSON.stringify(t.cell) : `cell ${t.cell}`) },
  ], { rowClass: staleClass, sortable: true, emptyText: 'No trainer has registered.' });

  const summary = h('div', { class: 'cards' });
  const cards = {};
  for (const [k, label] of [['alive', 'workers alive'], ['stale', 'stale'], ['threads', 'threads'], ['rate', 'trajectories / s'], ['trainers', 'trainers']]) {
    cards[k] = h('div', { class: 'v', 'data-testid': `fleet-${k}` }, '–');
    summary.append(h('div', { class: 'card' }, cards[k], h('div', { class: 'k' }, label)));
  }
  const chartBox = h('div');
  root.append(
    h('h2', {}, 'Fleet'),
    summary,
    panel('Fleet throughput (running datasets, since the dashboard opened)', chartBox),
    panel('Workers', h('div', { class: 'scroll' }, workers.el)),
    panel('Trainers', h('div', { class: 'scroll' }, trainers.el)),
  );
  const chart = new LineChart(chartBox, { height: 180, series: [{ label: 'trajectories / s' }, { label: 'alive workers', stroke: '#9333ea' }], x: { time: true }, y: { label: 'per second' } });
  ctx.onCleanup(() => chart.destroy());
  ctx.onSnapshot(() => { if (history[0].length > 1) chart.setData(history); });

  ctx.every(2000, async () => {
    const list = await get('/api/v1/workers');
    workers.update(list);
    const alive = list.filter((w) => w.state === 'alive');
    const rate = alive.reduce((a, w) => a + w.trajectories_per_second, 0);
    cards.alive.textContent = alive.length;
    cards.stale.textContent = alive.filter((w) => w.seconds_since_last_poll > STALE_S).length;
    cards.threads.textContent = alive.reduce((a, w) => a + w.threads, 0);
    cards.rate.textContent = sig(rate, 3);
  });
  ctx.every(3000, async () => {
    const list = await getOptional('/api/v1/trainers');
    if (list === null) {
      trainers.emptyEl.textContent = 'No trainers: this coordinator does not serve /api/v1/trainers yet.';
      trainers.update([]);
      cards.trainers.textContent = '–';
      return;
    }
    trainers.update(list);
    cards.trainers.textContent = list.filter((t) => t.state === 'alive').length;
  });
}

