// Sweep: units × layers heatmaps of the test MAE per objective and activation, the cells
// table (best-not-last metrics), live loss curves of running cells, and a cell's detail
// with its learning-rate finder curve; for an on-policy aggregation sweep, its rounds
// (dataset added, trajectories so far, the evaluation after each). Built once; every poll
// only updates what changed.

import { get, getOptional, post } from '../api.js';
import { h, panel, num, sig, badge, progressBar, barLegend, KeyedTable, empty, clear, toast, reportError, when } from '../ui.js';
import { LineChart, verticalMarks, heatColour } from '../charts.js';
import { rerunFailed, priorityControl } from './overview.js';

const METRICS = {
  mae_normalised: { label: 'test MAE (normalised)', value: (c) => c.test?.mae_normalised },
  mae_thrust: { label: 'test MAE thrust (N)', value: (c) => c.test?.mae_thrust },
  mae_pitch_rate: { label: 'test MAE pitch rate (rad/s)', value: (c) => c.test?.mae_pitch_rate },
  best_validation_loss: { label: 'best validation loss', value: (c) => c.best_validation_loss },
};

export async function chooseSweep(root, title, hashPrefix) {
  const list = await getOptional('/api/v1/sweeps');
  root.append(h('h2', {}, title));
  if (list === null) {
    root.append(empty('No sweeps: this coordinator does not serve /api/v1/sweeps yet.'));
    return;
  }
  const items = Array.isArray(list) ? list : list.items || [];
  if (!items.length) {
    root.append(empty('No sweeps yet. Submit one from the Overview page.'));
    return;
  }
  const pick = [...items].sort((a, b) => b.id - a.id).find((s) => s.state === 'running') || items.reduce((a, b) => (b.id > a.id ? b : a));
  location.replace(`${hashPrefix}/${pick.id}`);
}

const groupKey = (c) => `${c.dataset_id}|${c.objective}`;
const cellKey = (c) => `${c.dataset_id}|${c.objective}|${c.activation}|${c.units}|${c.layers}`;

// One heatmap table per (dataset, objective) × activation; tds addressed by cellKey.
class Heatmaps {
  constructor(el, onPick) {
    this.el = el;
    this.onPick = onPick;
    this.shape = '';
    this.tds = new Map();
  }
  build(grid, cells) {
    const groups = [...new Map(cells.map((c) => [groupKey(c), c])).values()];
    const shape = JSON.stringify([grid, groups.map(groupKey)]);
    if (shape === this.shape) return;
    this.shape = shape;
    this.tds.clear();
    clear(this.el);
    const units = grid.units || [...new Set(cells.map((c) => c.units))].sort((a, b) => a - b);
    const layers = grid.layers || [...new Set(cells.map((c) => c.layers))].sort((a, b) => a - b);
    const acts = grid.activations || [...new Set(cells.map((c) => c.activation))];
    for (const g of groups) {
      for (const act of acts) {
        const head = h('tr', {}, h('th', {}, 'layers \\ units'), ...units.map((u) => h('th', {}, u)));
        const body = layers.map((l) => h('tr', {}, h('th', {}, l), ...units.map((u) => {
          const key = `${g.dataset_id}|${g.objective}|${act}|${u}|${l}`;
          const td = h('td', { 'data-key': key, class: 'state-queued', text: '·' });
          td.addEventListener('click', () => td.cell && this.onPick(td.cell));
          this.tds.set(key, td);
          return td;
        })));
        this.el.append(h('div', {},
          h('div', { class: 'chart-title' }, `${String(g.objective).toUpperCase()} (dataset #${g.dataset_id}) · ${act}`),
          h('table', { class: 'heatmap' }, h('thead', {}, head), h('tbody', {}, ...body))));
      }
    }
  }
  update(cells, metric, selected) {
    const values = cells.map((c) => METRICS[metric].value(c)).filter((v) => Number.isFinite(v) && v > 0);
    const [lo, hi] = [Math.log(Math.min(...values)), Math.log(Math.max(...values))];
    // The best cell per group and activation is marked.
    const best = new Map();
    for (const c of cells) {
      const v = METRICS[metric].value(c);
      if (!Number.isFinite(v)) continue;
      const k = `${groupKey(c)}|${c.activation}`;
      if (!best.has(k) || v < best.get(k).v) best.set(k, { v, key: cellKey(c) });
    }
    const bestKeys = new Set([...best.values()].map((b) => b.key));
    for (const c of cells) {
      const td = this.tds.get(cellKey(c));
      if (!td) continue;
      td.cell = c;
      const v = METRICS[metric].value(c);
      let text, cls, bg = '', fg = '';
      if (Number.isFinite(v)) {
        text = sig(v, 3);
        cls = 'state-done';
        const t = values.length > 1 && hi > lo ? (Math.log(v) - lo) / (hi - lo) : 0.3;
        ({ bg, fg } = heatColour(t));
      } else {
        text = c.state === 'running' ? `ep ${c.epochs ?? 0}` : c.state === 'failed' ? '✕' : c.state === 'done' ? '–' : '·';
        cls = `state-${c.state}`;
      }
      if (bestKeys.has(cellKey(c))) cls += ' best';
      if (selected === c.cell) cls += ' sel';
      const sig_ = `${text}|${cls}|${bg}`;
      if (td.sig === sig_) continue;
      td.sig = sig_;
      td.textContent = text;
      td.className = cls;
      td.style.background = bg;
      td.style.color = fg;
      td.title = `cell ${c.cell}: ${c.units}×${c.layers} ${c.activation}, ${c.state}${c.best_epoch != null ? `, best epoch ${c.best_epoch} of ${c.epochs}` : ''}`;
    }
  }
}

function lossChart(box, title, height = 200, legend = true) {
  let best = null;
  const chart = new LineChart(box, {
    title, height, legend,
    series: [{ label: 'train', stroke: '#2563eb' }, { label: 'validation', stroke: '#dc2626' }],
    x: { label: 'epoch' }, y: { label: 'loss', log: true },
    draw: verticalMarks(() => [{ x: best, colour: '#16a34a', label: 'best' }]),
  });
  chart.show = (cell) => {
    const hist = cell.history || [];
    best = cell.best_epoch;
    chart.setData([hist.map((e) => e.epoch), hist.map((e) => e.train_loss), hist.map((e) => e.validation_loss)]);
  };
  return chart;
}

export async function mount(root, args, ctx) {
  if (!args[0]) return chooseSweep(root, 'Sweep', '#/sweep');
  const id = Number(args[0]);
  const first = await getOptional(`/api/v1/sweeps/${id}`);
  if (first === null) {
    root.append(h('h2', {}, `Sweep #${id}`), empty('This sweep does not exist, or this coordinator has no sweep API yet.'));
    return;
  }
  let metric = 'mae_normalised';
  let selected = args[1] !== undefined ? Number(args[1]) : null;
  let cells = [];

  const stateEl = h('span');
  const cancelBtn = h('button', { class: 'small danger', onclick: async () => {
    if (!confirm(`Cancel sweep #${id}?`)) return;
    try { await post(`/api/v1/sweeps/${id}/cancel`); toast(`Sweep #${id} cancelled`); } catch (e) { reportError(e); }
  } }, 'cancel');
  const priority = priorityControl('sweeps', id);
  const rerunBtn = h('button', { class: 'small secondary', onclick: () => rerunFailed('sweeps', id) }, 'rerun failed cells');
  const bar = progressBar();
  const counts = h('p', { class: 'muted' });
  const bestBox = h('div');
  const metricSelect = h('select', { onchange: () => { metric = metricSelect.value; heat.update(cells, metric, selected); } },
    ...Object.entries(METRICS).map(([k, m]) => h('option', { value: k }, m.label)));
  const heatBox = h('div', { class: 'heatmaps' });
  const heat = new Heatmaps(heatBox, (c) => select(c.cell));
  const runningBox = h('div', { class: 'mini-charts' });
  const runningNote = h('p', { class: 'hint' });
  const detailBox = h('div');

  const pct = (v) => (Number.isFinite(v) ? `${sig(v, 3)} %` : '–');
  const share = (v) => (Number.isFinite(v) ? `${sig(100 * v, 3)} %` : '–');
  const ball = (r, radius) => r.evaluation?.balls?.find((b) => b.radius === radius)?.share;
  const rounds = new KeyedTable([
    { key: 'round', label: 'round', num: true, value: (r) => r.round },
    { key: 'dataset', label: 'dataset (parent)', value: (r) => `#${r.dataset_id}${r.parent_dataset_id != null ? ` (#${r.parent_dataset_id})` : ''}` },
    { key: 'solves', label: 'solves', num: true, value: (r) => `${r.converged}/${r.solves}` },
    { key: 'total', label: 'trajectories so far', num: true, value: (r) => r.total_solves },
    { key: 'dataset_state', label: 'solving', value: (r) => r.dataset_state },
    { key: 'training', label: 'training', value: (r) => r.training_state },
    { key: 'trained_on', label: 'trained on', num: true, value: (r) => r.trained_on ?? '–' },
    { key: 'mae', label: 'test MAE', num: true, value: (r) => sig(r.test_mae_normalised, 3) },
    { key: 'optimality', label: 'optimality mean', num: true, value: (r) => pct(r.evaluation?.optimality_mean_pct) },
    { key: 'median', label: 'median', num: true, value: (r) => pct(r.evaluation?.optimality_median_pct) },
    { key: 'failed', label: 'failed flights', num: true, value: (r) => (r.evaluation ? `${r.evaluation.failed}/${r.evaluation.flights}` : '–') },
    { key: 'success', label: 'success', num: true, value: (r) => share(r.evaluation?.success_rate) },
    { key: 'ball', label: 'in 1e-3 ball', num: true, value: (r) => share(ball(r, 1e-3)) },
  ], { key: (r) => r.round, onClick: (r) => select(r.cell), emptyText: 'No round yet.' });
  const roundsPanel = panel('Aggregation rounds', h('p', { class: 'hint' }), h('div', { class: 'scroll' }, rounds.el));
  roundsPanel.style.display = first.aggregation ? '' : 'none';

  const table = new KeyedTable([
    { key: 'cell', label: 'cell', num: true, value: (c) => c.cell },
    { key: 'objective', label: 'objective', value: (c) => `${c.objective} (#${c.dataset_id})` },
    { key: 'units', label: 'units', num: true, value: (c) => c.units },
    { key: 'layers', label: 'layers', num: true, value: (c) => c.layers },
    { key: 'activation', label: 'activation', value: (c) => c.activation },
    { key: 'state', label: 'state', value: (c) => c.state },
    { key: 'trainer', label: 'trainer', num: true, value: (c) => c.trainer_id ?? '–' },
    { key: 'epochs', label: 'epochs', num: true, value: (c) => c.epochs },
    { key: 'best_epoch', label: 'best epoch', num: true, value: (c) => c.best_epoch ?? '–' },
    { key: 'best_val', label: 'best val. loss', num: true, value: (c) => sig(c.best_validation_loss, 3), sort: (c) => c.best_validation_loss ?? Infinity },
    { key: 'mae', label: 'test MAE', num: true, value: (c) => sig(c.test?.mae_normalised, 3), sort: (c) => c.test?.mae_normalised ?? Infinity },
    { key: 'ratio', label: 'vs constant', num: true, value: (c) => (c.test ? `${sig(c.test.mae_normalised / c.test.constant_mae_normalised, 2)}×` : '–'), sort: (c) => (c.test ? c.test.mae_normalised / c.test.constant_mae_normalised : Infinity) },
  ], { key: (c) => c.cell, sortable: true, onClick: (c) => select(c.cell), rowClass: (c) => (c.cell === selected ? 'sel' : ''), emptyText: 'No cells.' });

  root.append(
    h('div', { class: 'row' }, h('h2', {}, `Sweep #${id} · ${first.name} · `, stateEl), h('span', { class: 'spacer' }),
      h('a', { class: 'button secondary', href: `#/tables/${id}` }, 'Tables'), h('a', { class: 'button secondary', href: `#/flight/${id}` }, 'Flight'), priority.el, rerunBtn, cancelBtn),
    h('div', { class: 'panel' }, bar, h('div', { style: { height: '6px' } }), barLegend(), counts, bestBox),
    roundsPanel,
    panel('Heatmap', h('div', { class: 'row' }, h('label', {}, 'metric', metricSelect), h('span', { class: 'hint' }, 'Darker is better (log colour scale); the best cell of each map is underlined; click a cell for its curves.')), h('div', { style: { height: '8px' } }), heatBox),
    panel('Running cells: live loss curves', runningNote, runningBox),
    panel('Cell', detailBox),
    panel('Cells', h('div', { class: 'scroll' }, table.el)),
  );

  const showSweep = (s) => {
    stateEl.replaceChildren(badge(s.state));
    cancelBtn.style.display = s.state === 'running' ? '' : 'none';
    priority.set(s.priority);
    const c = s.cells;
    rerunBtn.style.display = c.failed > 0 && s.state !== 'cancelled' ? '' : 'none';
    bar.set({ total: c.total, done: c.done, failed: c.failed, running: c.running });
    counts.textContent = `${c.done} done · ${c.running} running · ${c.queued} queued · ${c.failed} failed of ${c.total} cells · datasets ${s.datasets.map((d) => `#${d}`).join(', ')} · grid units ${JSON.stringify(s.grid.units)} × layers ${JSON.stringify(s.grid.layers)} × ${JSON.stringify(s.grid.activations)} · created ${when(s.created_at)}`;
    const a = s.aggregation;
    if (a) {
      roundsPanel.querySelector('.hint').textContent = `${a.rounds} rounds after the first of ${a.solves_per_round} solves each, picked by ${a.pick} from ${a.flights_per_round} flights a round; click a round for its cell.`;
    }
    bestBox.replaceChildren(...(s.best || []).map((b) => h('span', { class: 'badge done', style: { marginRight: '8px', cursor: 'pointer' }, onclick: () => select(b.cell) },
      `best ${b.objective} ${b.activation}: ${b.units}×${b.layers} MAE ${sig(b.test_mae_normalised, 3)}`)));
  };
  showSweep(first);

  // ---- the selected cell ----
  let detail = null;
  const buildDetail = () => {
    clear(detailBox);
    if (selected === null) {
      detailBox.append(empty('Click a heatmap cell or a table row.'));
      return null;
    }
    const info = h('dl', { class: 'kv' });
    const lossBox = h('div');
    const lrBox = h('div');
    const lrNote = h('p', { class: 'hint' });
    const evalBox = h('div');
    const triesBox = h('div');
    detailBox.append(h('div', { class: 'grid three' }, h('div', {}, info, triesBox, evalBox), lossBox, h('div', {}, lrBox, lrNote)));
    const loss = lossChart(lossBox, 'train / validation loss');
    let marks = [];
    const lr = new LineChart(lrBox, {
      title: 'learning-rate finder', height: 200,
      series: [{ label: 'loss', stroke: '#94a3b8' }, { label: 'smoothed', stroke: '#2563eb' }],
      x: { label: 'learning rate', log: true }, y: { label: 'loss', log: true },
      draw: verticalMarks(() => marks),
    });
    const d = {
      destroy() { loss.destroy(); lr.destroy(); },
      show(c) {
        const kv = [
          ['cell', `${c.cell}: ${c.units}×${c.layers} ${c.activation}`], ['objective', `${c.objective} (dataset #${c.dataset_id})`],
          ['state', c.state], ['trainer', c.trainer_id ?? '–'], ['epochs', c.epochs], ['best epoch', c.best_epoch ?? '–'],
          ['best validation loss', sig(c.best_validation_loss, 4)],
          ['test MAE (normalised)', sig(c.test?.mae_normalised, 4)], ['test MAE thrust', c.test ? `${sig(c.test.mae_thrust, 4)} N` : '–'],
          ['test MAE pitch rate', c.test ? `${sig(c.test.mae_pitch_rate, 4)} rad/s` : '–'],
          ['constant predictor MAE', sig(c.test?.constant_mae_normalised, 4)],
        ];
        info.replaceChildren(...kv.flatMap(([k, v]) => [h('dt', {}, k), h('dd', {}, String(v))]));
        // A cell whose try diverged trained again at a tenth of the rate: one row per try.
        const tries = c.tries || [];
        triesBox.replaceChildren(...(tries.length > 1 ? [
          h('h3', { style: { marginTop: '10px' } }, `training tries (${tries.length})`),
          h('table', { class: 'tries' },
            h('tr', {}, ...['try', 'from rate', 'epochs', 'stop', 'why'].map((t) => h('th', {}, t))),
            ...tries.map((t, i) => h('tr', { class: t.kept ? 'kept' : '' },
              h('td', {}, `${i + 1}${t.kept ? ' (kept)' : ''}`), h('td', {}, sig(t.learning_rate, 2)), h('td', {}, String(t.epochs)),
              h('td', {}, t.stop_reason), h('td', {}, t.why)))),
        ] : []));
        loss.show(c);
        const f = c.lr_finder;
        if (f && f.curve && f.curve.length) {
          marks = [{ x: f.suggested_lr, colour: '#16a34a', label: `suggested ${sig(f.suggested_lr, 2)}` }, { x: f.steepest_lr, colour: '#ea580c', label: 'steepest' }];
          lr.setData([f.curve.map((p) => p.lr), f.curve.map((p) => p.loss), f.curve.map((p) => p.smoothed)]);
          lrNote.textContent = `steepest descent at ${sig(f.steepest_lr, 3)}, rounded up to ${sig(f.suggested_lr, 2)}`;
        } else {
          lr.setData([[], [], []]);
          lrNote.textContent = 'No learning-rate finder run for this cell (yet).';
        }
        evalBox.replaceChildren(...(c.evaluation ? [h('h3', { style: { marginTop: '10px' } }, 'evaluation'), h('pre', { class: 'json' }, JSON.stringify(c.evaluation, null, 1))] : []));
      },
    };
    return d;
  };
  let lastDetailState = null;
  const loadDetail = async () => {
    if (selected === null || !detail) return;
    const c = await getOptional(`/api/v1/sweeps/${id}/cells/${selected}`);
    if (c) { detail.show(c); lastDetailState = c.state; }
  };
  function select(cell) {
    selected = cell;
    history.replaceState(null, '', `#/sweep/${id}/${cell}`);
    if (detail) detail.destroy();
    detail = buildDetail();
    lastDetailState = null;
    heat.update(cells, metric, selected);
    table.update(cells);
    loadDetail().catch(reportError);
  }
  detail = buildDetail();
  ctx.onCleanup(() => detail && detail.destroy());

  // ---- running cells ----
  const minis = new Map();
  ctx.onCleanup(() => minis.forEach((m) => m.chart.destroy()));
  const updateRunning = async () => {
    const running = cells.filter((c) => c.state === 'running').slice(0, 8);
    runningNote.textContent = running.length ? `${running.length} running${cells.filter((c) => c.state === 'running').length > 8 ? ' (first 8 shown)' : ''}` : 'No cell is training right now.';
    const keep = new Set(running.map((c) => c.cell));
    for (const [k, m] of minis) {
      if (!keep.has(k)) { m.chart.destroy(); m.box.remove(); minis.delete(k); }
    }
    await Promise.all(running.map(async (c) => {
      let m = minis.get(c.cell);
      if (!m) {
        const box = h('div', { class: 'clickable', onclick: () => select(c.cell) });
        runningBox.append(box);
        m = { box, chart: lossChart(box, `cell ${c.cell}: ${c.objective} ${c.units}×${c.layers} ${c.activation} (blue train, red validation)`, 150, false) };
        minis.set(c.cell, m);
      }
      const detailed = await getOptional(`/api/v1/sweeps/${id}/cells/${c.cell}`);
      if (detailed) m.chart.show(detailed);
    }));
  };

  ctx.every(3000, async () => {
    const [s, list, roundList] = await Promise.all([getOptional(`/api/v1/sweeps/${id}`), getOptional(`/api/v1/sweeps/${id}/cells`),
      first.aggregation ? getOptional(`/api/v1/sweeps/${id}/rounds`) : null]);
    if (s) showSweep(s);
    if (roundList) rounds.update(roundList);
    cells = (list && (Array.isArray(list) ? list : list.items)) || [];
    heat.build(s ? s.grid : first.grid, cells);
    heat.update(cells, metric, selected);
    table.update(cells);
    await updateRunning();
    if (selected !== null && (lastDetailState === null || lastDetailState === 'running' || lastDetailState === 'queued')) await loadDetail();
  });
}

