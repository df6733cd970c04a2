// Overview: datasets (live from the event stream) and sweeps (polled), with progress,
// rate and ETA, and the forms to submit new ones.

import { get, getOptional, post } from '../api.js';
import { h, panel, sig, duration, progressBar, barLegend, KeyedTable, memo, toast, field, parseList, when, reportError } from '../ui.js';

// A dataset view from GET /api/v1/datasets in the event stream's compact shape.
export function compactDataset(v) {
  const p = v.progress;
  return {
    id: v.id, state: v.state, priority: v.priority, objective: v.spec?.objective ?? '', total: p.total, done: p.done, failed: p.failed,
    leased: p.leased, queued: p.queued, cancelled: p.cancelled, trajectories_per_second: p.trajectories_per_second,
    eta_seconds: p.eta_seconds, shards_sealed: p.shards_sealed, shards_total: p.shards_total,
  };
}

export function datasetTable({ onCancel }) {
  const bars = new Map();
  const buttons = new Map();
  return new KeyedTable([
    { key: 'id', label: 'id', value: (d) => h('a', { href: `#/dataset/${d.id}` }, `#${d.id}`), sort: (d) => d.id },
    { key: 'objective', label: 'objective', value: (d) => d.objective },
    { key: 'state', label: 'state', value: (d) => d.state },
    { key: 'priority', label: 'priority', num: true, value: (d) => d.priority },
    { key: 'progress', label: 'progress', value: (d) => {
      const bar = memo(bars, d.id, progressBar);
      bar.set({ total: d.total, done: d.done, failed: d.failed, running: d.leased });
      return bar;
    } },
    { key: 'done', label: 'done', num: true, value: (d) => d.done },
    { key: 'failed', label: 'failed', num: true, value: (d) => d.failed },
    { key: 'running', label: 'running', num: true, value: (d) => d.leased },
    { key: 'queued', label: 'queued', num: true, value: (d) => d.queued },
    { key: 'total', label: 'total', num: true, value: (d) => d.total },
    { key: 'rate', label: 'traj/s', num: true, value: (d) => (d.state === 'running' ? sig(d.trajectories_per_second, 3) : '–') },
    { key: 'eta', label: 'ETA', num: true, value: (d) => (d.state === 'running' ? duration(d.eta_seconds) : '–') },
    { key: 'actions', label: '', value: (d) => {
      if (d.state !== 'running') return '';
      return memo(buttons, d.id, () => h('button', { class: 'small danger', onclick: () => onCancel(d) }, 'cancel'));
    } },
  ], { rowClass: (d) => `state-${d.state}`, emptyText: 'No datasets yet: submit one below.' });
}

export async function cancelDataset(d) {
  if (!confirm(`Cancel dataset #${d.id}? Sealed shards stay available.`)) return;
  try {
    await post(`/api/v1/datasets/${d.id}/cancel`);
    toast(`Dataset #${d.id} cancelled`);
  } catch (e) { reportError(e); }
}

// kind: 'datasets' or 'sweeps'.
export async function rerunFailed(kind, id) {
  const what = kind === 'datasets' ? 'Dataset' : 'Sweep';
  try {
    const r = await post(`/api/v1/${kind}/${id}/rerun-failed`);
    toast(r.requeued_jobs
      ? `${what} #${id}: ${r.requeued_jobs} failed jobs queued again${r.reopened_shards ? `, ${r.reopened_shards} shards reopened` : ''}`
      : `${what} #${id}: no job ran out of attempts (solver outcomes are not rerun: they would come out the same)`);
  } catch (e) { reportError(e); }
}

// The queue serves higher priorities first; returns { el, set(priority) } to follow the view.
export function priorityControl(kind, id) {
  const input = h('input', { type: 'number', step: 1, size: 4, 'aria-label': 'priority', style: { width: '5em' } });
  let shown = null;
  const apply = async () => {
    const priority = Number(input.value);
    if (!Number.isInteger(priority)) return reportError(new Error('priority: an integer'));
    try {
      await post(`/api/v1/${kind}/${id}/priority`, { priority });
      shown = priority;
      toast(`Priority of #${id} set to ${priority}`);
    } catch (e) { reportError(e); }
  };
  const el = h('form', { class: 'inline', onsubmit: (e) => { e.preventDefault(); apply(); } },
    h('label', {}, 'priority', input), h('button', { type: 'submit', class: 'small secondary' }, 'set'));
  return {
    el,
    // The user's edit in progress is not overwritten by a refresh.
    set(priority) {
      if (document.activeElement === input || priority === shown) return;
      shown = priority;
      input.value = priority;
    },
  };
}

function sweepBest(s) {
  if (!s.best || !s.best.length) return '–';
  return s.best.map((b) => `${b.objective} ${sig(b.test_mae_normalised, 3)} (${b.units}×${b.layers} ${b.activation})`).join(' · ');
}

export function sweepTable() {
  const bars = new Map();
  const buttons = new Map();
  return new KeyedTable([
    { key: 'id', label: 'id', value: (s) => h('a', { href: `#/sweep/${s.id}` }, `#${s.id}`), sort: (s) => s.id },
    { key: 'name', label: 'name', value: (s) => s.name },
    { key: 'state', label: 'state', value: (s) => s.state },
    { key: 'priority', label: 'priority', num: true, value: (s) => s.priority },
    { key: 'progress', label: 'cells', value: (s) => {
      const bar = memo(bars, s.id, progressBar);
      bar.set({ total: s.cells.total, done: s.cells.done, failed: s.cells.failed, running: s.cells.running });
      return bar;
    } },
    { key: 'done', label: 'done', num: true, value: (s) => `${s.cells.done}/${s.cells.total}` },
    { key: 'running', label: 'running', num: true, value: (s) => s.cells.running },
    { key: 'failed', label: 'failed', num: true, value: (s) => s.cells.failed },
    { key: 'best', label: 'best test MAE (normalised)', value: sweepBest },
    { key: 'created', label: 'created', value: (s) => when(s.created_at) },
    { key: 'actions', label: '', value: (s) => {
      if (s.state !== 'running') return '';
      return memo(buttons, s.id, () => h('button', { class: 'small danger', onclick: async () => {
        if (!confirm(`Cancel sweep #${s.id}?`)) return;
        try { await post(`/api/v1/sweeps/${s.id}/cancel`); toast(`Sweep #${s.id} cancelled`); } catch (e) { reportError(e); }
      } }, 'cancel'));
    } },
  ], { emptyText: 'No sweeps yet.' });
}

const DATASET_PRESETS = [
  { label: 'Small QOC (200)', spec: { objective: 'qoc', trajectories: 200, nodes: 30, shard_size: 50 } },
  { label: 'Small TOC (200)', spec: { objective: 'toc', trajectories: 200, nodes: 30, shard_size: 50 } },
  { label: 'QOC 10 000', spec: { objective: 'qoc', trajectories: 10000, nodes: 30 } },
  { label: 'TOC 10 000', spec: { objective: 'toc', trajectories: 10000, nodes: 30 } },
];

function datasetForm() {
  const objective = h('select', { name: 'objective' }, h('option', { value: 'qoc' }, 'QOC'), h('option', { value: 'toc' }, 'TOC'));
  const trajectories = h('input', { type: 'number', min: 1, value: 200, name: 'trajectories' });
  const nodes = h('input', { type: 'number', min: 3, max: 500, value: 30, name: 'nodes' });
  const seed = h('input', { type: 'number', min: 0, value: Math.floor(Math.random() * 1e6), name: 'seed' });
  const shard = h('input', { type: 'number', min: 1, value: 1000, name: 'shard_size' });
  const submit = async (spec) => {
    try {
      const d = await post('/api/v1/datasets', spec);
      toast(`Dataset #${d.id} created (${d.progress.total} trajectories)`);
      location.hash = `#/dataset/${d.id}`;
    } catch (e) { reportError(e); }
  };
  const form = h('form', { class: 'inline', onsubmit: (e) => {
    e.preventDefault();
    submit({ objective: objective.value, trajectories: Number(trajectories.value), nodes: Number(nodes.value), seed: Number(seed.value), shard_size: Number(shard.value) });
  } },
  field('objective', objective), field('trajectories', trajectories), field('nodes K', nodes), field('seed', seed), field('shard size', shard),
  h('button', { type: 'submit' }, 'Submit dataset'));
  const presets = h('div', { class: 'row' }, h('span', { class: 'muted' }, 'Presets:'),
    ...DATASET_PRESETS.map((p) => h('button', { type: 'button', class: 'secondary small', onclick: () => submit({ ...p.spec, seed: Math.floor(Math.random() * 1e6) }) }, p.label)));
  return h('div', {}, presets, h('div', { style: { height: '8px' } }), form);
}

function sweepForm() {
  const name = h('input', { value: 'sweep', name: 'name', size: 12 });
  const datasets = h('input', { placeholder: '1, 2', name: 'datasets', size: 8 });
  const units = h('input', { value: '32, 64, 128', name: 'units', size: 14 });
  const layers = h('input', { value: '1, 2, 3', name: 'layers', size: 10 });
  const relu = h('input', { type: 'checkbox', checked: true });
  const softplus = h('input', { type: 'checkbox', checked: true });
  const training = h('textarea', { rows: 1, cols: 30, placeholder: '{"epochs": 50}  (optional JSON)' });
  const submit = async (body) => {
    try {
      const s = await post('/api/v1/sweeps', body);
      toast(`Sweep #${s.id} created`);
      location.hash = `#/sweep/${s.id}`;
    } catch (e) {
      reportError(e.status === 404 || e.status === 405 ? new Error('This coordinator has no sweep API yet.') : e);
    }
  };
  const form = h('form', { class: 'inline', onsubmit: (e) => {
    e.preventDefault();
    let t;
    try { t = training.value.trim() ? JSON.parse(training.value) : undefined; } catch { return reportError(new Error('training: not valid JSON')); }
    const acts = [relu.checked && 'relu', softplus.checked && 'softplus'].filter(Boolean);
    const body = { name: name.value, datasets: parseList(datasets.value), grid: { units: parseList(units.value), layers: parseList(layers.value), activations: acts } };
    if (t) body.training = t;
    submit(body);
  } },
  field('name', name), field('dataset ids', datasets), field('units', units), field('layers', layers),
  h('label', {}, 'activations', h('span', { class: 'row' }, h('span', {}, relu, ' relu'), h('span', {}, softplus, ' softplus'))),
  field('training', training), h('button', { type: 'submit' }, 'Submit sweep'));
  const presets = h('div', { class: 'row' }, h('span', { class: 'muted' }, 'Presets:'),
    h('button', { type: 'button', class: 'secondary small', onclick: () => submit({ preset: 'demo' }) }, 'Demo sweep'));
  return h('div', {}, presets, h('div', { style: { height: '8px' } }), form);
}

export async function mount(root, _args, ctx) {
  const cards = {};
  const card = (k, label) => (cards[k] = h('div', { class: 'v', 'data-testid': `card-${k}` }, '–'), h('div', { class: 'card' }, cards[k], h('div', { class: 'k' }, label)));
  const datasets = datasetTable({ onCancel: cancelDataset });
  const sweeps = sweepTable();
  const sweepNote = h('p', { class: 'hint' });
  root.append(
    h('h2', {}, 'Overview'),
    h('div', { class: 'cards' }, card('running', 'datasets running'), card('rate', 'trajectories / s'), card('workers', 'workers alive'), card('threads', 'solver threads'), card('sweeps', 'sweeps running')),
    panel('Datasets', barLegend(), h('div', { class: 'scroll', id: 'datasets-table' }, datasets.el)),
    panel('Sweeps', h('div', { class: 'scroll', id: 'sweeps-table' }, sweeps.el), sweepNote),
    h('div', { class: 'grid two' },
      panel('New dataset', datasetForm()),
      panel('New sweep', sweepForm())),
  );

  const show = (list, workers) => {
    datasets.update([...list].reverse());
    cards.running.textContent = list.filter((d) => d.state === 'running').length;
    cards.rate.textContent = sig(list.reduce((a, d) => a + (d.state === 'running' ? d.trajectories_per_second : 0), 0), 3);
    if (workers) {
      cards.workers.textContent = workers.alive;
      cards.threads.textContent = workers.threads;
    }
  };
  // Until the first event arrives, the REST list fills the table.
  if (!ctx.snapshot()) {
    const list = await get('/api/v1/datasets');
    if (!ctx.snapshot()) show(list.map(compactDataset), null);
  }
  ctx.onSnapshot((s) => show(s.datasets, s.workers));

  ctx.every(3000, async () => {
    const list = await getOptional('/api/v1/sweeps');
    if (list === null) {
      sweeps.emptyEl.textContent = 'No sweeps: this coordinator does not serve /api/v1/sweeps yet.';
      sweeps.update([]);
      cards.sweeps.textContent = '–';
      return;
    }
    const items = Array.isArray(list) ? list : list.items || [];
    sweeps.update([...items].sort((a, b) => b.id - a.id));
    cards.sweeps.textContent = items.filter((s) => s.state === 'running').length;
    sweepNote.textContent = items.length ? `${items.length} sweeps` : '';
  });
}

