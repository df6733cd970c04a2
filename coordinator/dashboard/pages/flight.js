// Flight: a trained cell flown from an initial state (and, where the dataset's problem samples
// its goals, to a chosen goal) against the optimal trajectory between them, labelled and drawn
// from the problem (GET /api/v1/problems/{name}); for a fixed-target problem, the
// ReLU-vs-softplus control profiles about the target (the paper's Fig. 7).

import { get, getOptional } from '../api.js';
import { h, panel, sig, empty, clear, field, reportError } from '../ui.js';
import { LineChart, PathChart, COLOURS } from '../charts.js';
import { pathPlane, axisLabel, goalsSampled, boxState, boxGoal } from '../problem.js';
import { chooseSweep } from './sweep.js';

const uPlot = window.uPlot;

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
  const cell = cells.find((c) => c.cell === wanted) || cells[0];
  // The form, the plane and the charts are the cell's dataset's problem's: choosing a cell of
  // another dataset mounts the page again for it.
  const cellSelect = h('select', { onchange: (e) => (location.hash = `#/flight/${id}/${e.target.value}`) }, ...cells.map((c) => h('option', { value: c.cell, selected: c.cell === cell.cell },
    `cell ${c.cell}: ${c.objective} ${c.units}×${c.layers} ${c.activation}${c.test ? ` · MAE ${sig(c.test.mae_normalised, 3)}` : ''}`)));
  const view = await get(`/api/v1/datasets/${cell.dataset_id}`);
  const problem = await get(`/api/v1/problems/${view.problem}`);
  const sampled = goalsSampled(problem);
  const { ix, iz, itheta } = pathPlane(problem);
  const numberInputs = (prefix, values) => problem.states.map((v, i) => h('input', { type: 'number', step: 'any', value: values[i], 'data-name': `${prefix}${v.name}`, style: { width: '80px' } }));
  const inputs = numberInputs('', boxState(problem));
  const goalInputs = sampled ? numberInputs('goal_', boxGoal(problem)) : [];
  const status = h('span', { class: 'hint' });
  const values = (els) => els.map((i) => Number(i.value));
  const fly = async () => {
    history.replaceState(null, '', `#/flight/${id}/${cell.cell}`);
    status.textContent = 'flying…';
    try {
      const goal = sampled ? `&goal=${values(goalInputs).join(',')}` : '';
      const r = await get(`/api/v1/sweeps/${id}/cells/${cell.cell}/flights?x0=${values(inputs).join(',')}${goal}`);
      show(r);
      status.textContent = '';
    } catch (e) {
      status.textContent = '';
      reportError(e);
    }
  };
  // A start (and its goal) from one of the dataset's solved trajectories: the `index`th, or
  // one at random.
  const fromDataset = async (andFly, index) => {
    try {
      const s = await get(`/api/v1/datasets/${cell.dataset_id}/samples?n=32`);
      // The page's own first fill keeps the box's values quietly; a click is told why not.
      if (!s.trajectories.length) return andFly && reportError(new Error('That dataset has no sealed trajectory to start from.'));
      const t = s.trajectories[index ?? Math.floor(Math.random() * s.trajectories.length)];
      t.x[0].forEach((v, i) => (inputs[i].value = v.toFixed(4)));
      if (sampled && t.goal) t.goal.forEach((v, i) => (goalInputs[i].value = v.toFixed(4)));
      if (andFly) await fly();
    } catch (e) { reportError(e); }
  };
  const pathBox = h('div');
  const controlBoxes = problem.controls.map(() => h('div'));
  const summary = h('p', { class: 'hint' });
  const unitsNote = h('p', { class: 'hint' }, `${view.problem}: ${problem.states.map(axisLabel).join(', ')} → ${problem.controls.map(axisLabel).join(', ')}`);
  const form = h('form', { class: 'inline', onsubmit: (e) => { e.preventDefault(); fly(); } },
    field('cell', cellSelect), ...inputs.map((inp, i) => field(problem.states[i].name, inp)));
  // The goal's fields start a line of their own in the wrapping form.
  const goalFields = sampled ? [h('div', { 'data-testid': 'flight-goal', style: { flexBasis: '100%', height: 0 } }), ...goalInputs.map((inp, i) => field(`goal ${problem.states[i].name}`, inp))] : [];
  form.append(...goalFields,
    h('button', { type: 'submit' }, 'Fly'), h('button', { type: 'button', class: 'secondary', onclick: () => fromDataset(true) }, 'State from the dataset'), status);
  root.append(
    panel(sampled ? 'Initial state and goal' : 'Initial state', unitsNote, form),
    h('div', { class: 'grid two' },
      panel(`Policy against optimal: ${problem.states[ix].name}–${problem.states[iz].name} path`, pathBox, summary),
      panel('Controls', ...controlBoxes)),
  );
  const path = new PathChart(pathBox, { height: 340, xLabel: axisLabel(problem.states[ix]), yLabel: axisLabel(problem.states[iz]) });
  const series = [{ label: 'policy', stroke: '#2563eb' }, { label: 'optimal', stroke: '#111827', dash: [5, 4] }];
  const controlCharts = problem.controls.map((c, k) => new LineChart(controlBoxes[k], { title: axisLabel(c), height: 160, series, x: { label: 't (s)' }, y: { label: c.unit } }));
  ctx.onCleanup(() => { path.destroy(); controlCharts.forEach((c) => c.destroy()); });

  function show(r) {
    const line = (p, label, colour, dash) => ({ label, colour, dash, x: p.x.map((s) => s[ix]), z: p.x.map((s) => s[iz]), theta: itheta >= 0 ? p.x.map((s) => s[itheta]) : null });
    const lines = [];
    if (r.policy) lines.push(line(r.policy, `policy (cell ${cell.cell} ${cell.activation})`, '#2563eb'));
    if (r.optimal) lines.push(line(r.optimal, 'optimal', '#111827', [5, 4]));
    path.setPaths(lines, r.target ? [r.target[ix], r.target[iz]] : null);
    const parts = [r.policy, r.optimal].filter(Boolean);
    const pad = (d) => (parts.length === 2 ? d : [...d, d[0].map(() => null)]);
    controlCharts.forEach((chart, k) => chart.setData(pad(uPlot.join(parts.map((p) => [p.t, p.u.map((u) => u[k])])))));
    const end = (p) => (p ? p.x[p.x.length - 1] : null);
    const fmt = (s) => (s ? `(${s.map((v) => sig(v, 3)).join(', ')})` : '–');
    const cost = (j) => (Number.isFinite(j) ? `, J ${sig(j, 4)}` : '');
    summary.textContent = `policy flies ${sig(r.policy?.t.at(-1), 3)} s to ${fmt(end(r.policy))}${cost(r.policy_cost)}; optimal T = ${sig(r.optimal?.t.at(-1), 3)} s${cost(r.optimal_cost)}${r.target ? `; goal ${fmt(r.target)}` : ''}`;
  }
  await fromDataset(false, 0);
  // Profiles about one target mean nothing where every trajectory has its own goal.
  if (!sampled) await profilesPanel(root, id, ctx);
  clear(status);
  if (wanted !== null) fly();
}

// The ReLU-vs-softplus control profiles about the target (the paper's Fig. 7).
async function profilesPanel(root, id, ctx) {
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
}
