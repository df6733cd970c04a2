// Flight: a trained cell flown from an initial state against the optimal trajectory from
// the same state, and the ReLU-vs-softplus control profiles (the paper's Fig. 7).

import { get, getOptional } from '../api.js';
import { h, panel, sig, empty, clear, field, reportError } from '../ui.js';
import { LineChart, PathChart, COLOURS } from '../charts.js';
import { chooseSweep } from './sweep.js';

const uPlot = window.uPlot;
const NAMES = ['x', 'vx', 'z', 'vz', 'theta'];
// The paper's example initial state (Fig. 2).
const EXAMPLE = [-5, 2, 0, 2, 0];

// Finds, in a {columns, rows} profiles table, the series "thrust against z" and "pitch rate
// against x" per network. Returns null when the table has another shape.
export function profileSeries(t) {
  if (!t || !t.columns || !t.rows.length) return null;
  const cols = t.columns.map((c) => String(c).toLowerCase());
  const at = (...names) => cols.findIndex((c) => names.includes(c));
  const like = (re) => cols.findIndex((c) => re.test(c));
  const group = [at('cell'), at('activation'), at('units'), at('layers'), at('objective')].filter((i) => i >= 0);
  const label = (r) => group.map((i) => r[i]).join(' ');
  const thrust = like(/thrust|^u1$|^f$/);
  const pitch = like(/pitch|^u2$|omega/);
  const variable = at('variable', 'varied', 'axis', 'sweep_variable');
  const value = at('value', 'state_value', 'at', 'position');
  const out = { thrust: new Map(), pitch: new Map() };
  const add = (m, key, xv, yv) => {
    if (!Number.isFinite(xv) || !Number.isFinite(yv)) return;
    if (!m.has(key)) m.set(key, [[], []]);
    m.get(key)[0].push(xv);
    m.get(key)[1].push(yv);
  };
  if (variable >= 0 && value >= 0) {
    for (const r of t.rows) {
      const v = String(r[variable]).toLowerCase();
      if (v === 'z' && thrust >= 0) add(out.thrust, label(r), r[value], r[thrust]);
      if (v === 'x' && pitch >= 0) add(out.pitch, label(r), r[value], r[pitch]);
    }
  } else {
    const z = at('z'), x = at('x');
    if (z < 0 && x < 0) return null;
    for (const r of t.rows) {
      if (z >= 0 && thrust >= 0) add(out.thrust, label(r), r[z], r[thrust]);
      if (x >= 0 && pitch >= 0) add(out.pitch, label(r), r[x], r[pitch]);
    }
  }
  if (!out.thrust.size && !out.pitch.size) return null;
  return out;
}

export async function mount(root, args, ctx) {
  if (!args[0]) return chooseSweep(root, 'Flight', '#/flight');
  const id = Number(args[0]);
  const cellsResp = await getOptional(`/api/v1/sweeps/${id}/cells`);
  root.append(h('div', { class: 'row' }, h('h2', {}, `Flight · sweep #${id}`), h('span', { class: 'spacer' }), h('a', { class: 'button secondary', href: `#/sweep/${id}` }, 'Sweep')));
  const cells = ((cellsResp && (Array.isArray(cellsResp) ? cellsResp : cellsResp.items)) || []).filter((c) => c.state === 'done');
  if (!cells.length) {
    root.append(empty(cellsResp === null ? 'No sweep API on this coordinator yet.' : 'No trained cell in this sweep yet: flights appear when cells are done.'));
    return;
  }
  const wanted = args[1] !== undefined ? Number(args[1]) : null;
  const cellSelect = h('select', {}, ...cells.map((c) => h('option', { value: c.cell, selected: c.cell === wanted },
    `cell ${c.cell}: ${c.objective} ${c.units}×${c.layers} ${c.activation}${c.test ? ` · MAE ${sig(c.test.mae_normalised, 3)}` : ''}`)));
  const inputs = NAMES.map((n, i) => h('input', { type: 'number', step: 'any', value: EXAMPLE[i], 'data-name': n, style: { width: '80px' } }));
  const status = h('span', { class: 'hint' });
  const fly = async () => {
    const c = cells.find((x) => x.cell === Number(cellSelect.value));
    const x0 = inputs.map((i) => Number(i.value));
    history.replaceState(null, '', `#/flight/${id}/${c.cell}`);
    status.textContent = 'flying…';
    try {
      const r = await get(`/api/v1/sweeps/${id}/cells/${c.cell}/flights?x0=${x0.join(',')}`);
      show(r, c);
      status.textContent = '';
    } catch (e) {
      status.textContent = '';
      reportError(e);
    }
  };
  const fromDataset = async () => {
    const c = cells.find((x) => x.cell === Number(cellSelect.value));
    try {
      const s = await get(`/api/v1/datasets/${c.dataset_id}/samples?n=32`);
      if (!s.trajectories.length) return reportError(new Error('That dataset has no sealed trajectory to start from.'));
      const t = s.trajectories[Math.floor(Math.random() * s.trajectories.length)];
      t.x[0].forEach((v, i) => (inputs[i].value = v.toFixed(4)));
      await fly();
    } catch (e) { reportError(e); }
  };
  const pathBox = h('div');
  const thrustBox = h('div');
  const rateBox = h('div');
  const summary = h('p', { class: 'hint' });
  root.append(
    panel('Initial state', h('form', { class: 'inline', onsubmit: (e) => { e.preventDefault(); fly(); } },
      field('cell', cellSelect), ...inputs.map((inp, i) => field(NAMES[i], inp)),
      h('button', { type: 'submit' }, 'Fly'), h('button', { type: 'button', class: 'secondary', onclick: fromDataset }, 'State from the dataset'), status)),
    h('div', { class: 'grid two' },
      panel('Policy against optimal: x–z path', pathBox, summary),
      panel('Controls', thrustBox, rateBox)),
  );
  const path = new PathChart(pathBox, { height: 340 });
  const series = [{ label: 'policy', stroke: '#2563eb' }, { label: 'optimal', stroke: '#111827', dash: [5, 4] }];
  const thrust = new LineChart(thrustBox, { title: 'thrust F (N)', height: 160, series, x: { label: 't (s)' }, y: { label: 'N' } });
  const rate = new LineChart(rateBox, { title: 'pitch rate ω (rad/s)', height: 160, series, x: { label: 't (s)' }, y: { label: 'rad/s' } });
  ctx.onCleanup(() => { path.destroy(); thrust.destroy(); rate.destroy(); });

  function show(r, c) {
    const lines = [];
    if (r.policy) lines.push({ label: `policy (cell ${c.cell} ${c.activation})`, colour: '#2563eb', x: r.policy.x.map((p) => p[0]), z: r.policy.x.map((p) => p[2]), theta: r.policy.x.map((p) => p[4]) });
    if (r.optimal) lines.push({ label: 'optimal', colour: '#111827', dash: [5, 4], x: r.optimal.x.map((p) => p[0]), z: r.optimal.x.map((p) => p[2]), theta: r.optimal.x.map((p) => p[4]) });
    path.setPaths(lines, [0, 0]);
    const parts = [r.policy, r.optimal].filter(Boolean);
    const joined = (k) => uPlot.join(parts.map((p) => [p.t, p.u.map((u) => u[k])]));
    const pad = (d) => (parts.length === 2 ? d : [...d, d[0].map(() => null)]);
    thrust.setData(pad(joined(0)));
    rate.setData(pad(joined(1)));
    const end = (p) => (p ? p.x[p.x.length - 1] : null);
    const fmt = (s) => (s ? `(${s.map((v) => sig(v, 3)).join(', ')})` : '–');
    summary.textContent = `policy flies ${sig(r.policy?.t.at(-1), 3)} s to ${fmt(end(r.policy))}; optimal T = ${sig(r.optimal?.t.at(-1), 3)} s`;
  }

  // ---- ReLU vs softplus profiles ----
  const profThrust = h('div');
  const profPitch = h('div');
  const profNote = h('p', { class: 'hint' });
  root.append(panel('Control profiles about the target: ReLU against softplus', profNote, h('div', { class: 'grid two' }, profThrust, profPitch)));
  const profiles = await getOptional(`/api/v1/sweeps/${id}/tables/profiles?format=json`).catch(() => null);
  const s = profileSeries(profiles);
  if (!s) {
    profNote.textContent = 'No profiles yet: they appear once cells are evaluated (GET …/tables/profiles).';
  } else {
    const chart = (box, title, m, xLabel) => {
      if (!m.size) return;
      const keys = [...m.keys()];
      const c = new LineChart(box, { title, height: 220, series: keys.map((k, i) => ({ label: k, stroke: COLOURS[i % COLOURS.length], dash: /softplus/.test(k) ? undefined : [6, 3] })), x: { label: xLabel }, y: {} });
      ctx.onCleanup(() => c.destroy());
      c.setData(uPlot.join(keys.map((k) => m.get(k))));
    };
    chart(profThrust, 'thrust as z varies (other states 0)', s.thrust, 'z (m)');
    chart(profPitch, 'pitch rate as x varies (other states 0)', s.pitch, 'x (m)');
    profNote.textContent = 'Dashed: ReLU; solid: softplus.';
  }
  clear(status);
  if (wanted !== null) fly();
}
